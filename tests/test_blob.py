"""Blob columns: the one-buffer builder writes the same bytes as the per-row definition."""

import numpy as np
import pyarrow as pa
import pytest

from pipeline.store.blob import blob_array, decode_blob, decode_blob_column


def _planes(a: np.ndarray) -> bytes:
    """The definition, written out: little-endian bytes, floats as byte planes (all first bytes...)."""
    a = np.ascontiguousarray(a).ravel().astype(a.dtype.newbyteorder("<"))
    raw = a.view(np.uint8).reshape(-1, a.dtype.itemsize)
    if a.dtype.kind != "f":
        return raw.tobytes()
    return b"".join(raw[:, k].tobytes() for k in range(a.dtype.itemsize))


def test_blob_array_matches_the_definition_with_nulls_and_empty_rows():
    rng = np.random.default_rng(0)
    rows = [
        rng.standard_normal(601).astype(np.float32),
        None,
        np.arange(-3, 4, dtype=np.int64),
        np.zeros(0, np.float32),
        rng.standard_normal(5),  # float64
        np.array([True, False, True]),
        None,
    ]
    arr = blob_array(rows)
    arr.validate(full=True)
    assert arr.type == pa.binary() and len(arr) == len(rows) and arr.null_count == 2
    assert arr.to_pylist() == [None if r is None else _planes(r) for r in rows]
    for r, value in zip(rows, arr, strict=True):
        if r is not None:
            np.testing.assert_array_equal(decode_blob(value.as_py(), r.dtype), r)


def test_blob_array_decodes_back_as_a_column():
    rng = np.random.default_rng(1)
    rows = [rng.standard_normal(40).astype(np.float32) for _ in range(3)] + [rng.standard_normal(25).astype(np.float32)]
    values, mask = decode_blob_column(blob_array(rows), np.float32, 40, fill=-1)
    for k, r in enumerate(rows):
        np.testing.assert_array_equal(values[k, : len(r)], r)
        assert mask[k].sum() == len(r) and (values[k, len(r) :] == -1).all()


def test_blob_array_refuses_more_than_arrow_binary_holds(monkeypatch):
    import pipeline.store.blob as blob

    monkeypatch.setattr(blob, "_MAX_BINARY_BYTES", 100)
    with pytest.raises(ValueError, match="2 GiB"):
        blob.blob_array([np.zeros(20, np.float32), np.zeros(20, np.float32)])
