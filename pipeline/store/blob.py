"""Blobs: large numeric arrays stored as one binary value per row.

A Parquet list column costs a repetition/definition level per element (~8 ns each to decode);
WOMD's roadgraph has 60,000 values per scenario in `xyz` alone. A blob holds the array's
little-endian bytes. Floats are split into byte planes (all first bytes, then all second
bytes, ...), which zstd compresses ~30 % better than interleaved floats; integers and bools
are stored as they are (they compress well already, and need no decoding). Values stay
bit-exact. The dtype of each blob column is declared in `store_schema.BLOB_DTYPES`.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa


def _uses_planes(dt: np.dtype) -> bool:
    return dt.kind == "f" and dt.itemsize > 1


def encode_blob(a: np.ndarray) -> bytes:
    """1-D (or any) array -> blob bytes (row-major, little endian, floats as byte planes)."""
    a = np.asarray(a)
    out = np.empty(a.nbytes, dtype=np.uint8)
    _plane_bytes(a, out)
    return out.tobytes()


def decode_blob(buf: bytes | memoryview, dtype: np.dtype | str) -> np.ndarray:
    """Blob bytes -> 1-D array of `dtype` (native byte order)."""
    dt = np.dtype(dtype).newbyteorder("<")
    raw = np.frombuffer(buf, dtype=np.uint8)
    if raw.size % dt.itemsize:
        raise ValueError(f"blob of {raw.size} bytes is not a whole number of {dt} values")
    if _uses_planes(dt):
        raw = raw.reshape(dt.itemsize, -1).T.copy()
    return raw.view(dt).ravel().astype(dt.newbyteorder("="))


def _plane_bytes(a: np.ndarray, out: np.ndarray) -> None:
    """Write a's blob bytes into out (uint8, a.nbytes long) without an intermediate copy."""
    a = np.ascontiguousarray(a).ravel()
    a = a.astype(a.dtype.newbyteorder("<"), copy=False)
    raw = a.view(np.uint8)
    if not _uses_planes(a.dtype):
        out[:] = raw
        return
    planes = out.reshape(a.dtype.itemsize, -1)
    interleaved = raw.reshape(-1, a.dtype.itemsize)
    for k in range(a.dtype.itemsize):  # one strided read per plane, written in place
        planes[k] = interleaved[:, k]


_MAX_BINARY_BYTES = 2**31 - 1  # pa.binary() offsets are int32


def blob_array(rows: list[np.ndarray | None]) -> pa.Array:
    """Rows of arrays (or None) -> a pa.binary() array of blobs, written into one buffer.

    Same bytes as `encode_blob` per row; building the Arrow buffers directly took a shard's blob
    columns ~2x faster than pa.array over a list of bytes objects (which copies every blob twice).
    """
    sizes = np.array([0 if r is None else np.asarray(r).nbytes for r in rows], dtype=np.int64)
    offsets = np.zeros(len(rows) + 1, dtype=np.int64)
    np.cumsum(sizes, out=offsets[1:])
    if offsets[-1] > _MAX_BINARY_BYTES:
        raise ValueError(f"blob column of {offsets[-1]} bytes exceeds Arrow's 2 GiB binary limit: fewer rows per shard")
    data = np.empty(int(offsets[-1]), dtype=np.uint8)
    for r, start, stop in zip(rows, offsets[:-1], offsets[1:], strict=True):
        if r is not None:
            _plane_bytes(np.asarray(r), data[start:stop])
    valid = np.array([r is not None for r in rows], dtype=bool)
    validity = None if valid.all() else pa.py_buffer(np.packbits(valid, bitorder="little"))
    buffers = [validity, pa.py_buffer(offsets.astype(np.int32)), pa.py_buffer(data)]
    return pa.Array.from_buffers(pa.binary(), len(rows), buffers, null_count=int((~valid).sum()))


def _values(data: np.ndarray, rows: int, n: int, dt: np.dtype) -> np.ndarray:
    """`rows` back-to-back blobs of n values each (uint8 buffer) -> (rows, n) array of dt."""
    if not _uses_planes(dt):
        return data.view(dt).reshape(rows, n).astype(dt.newbyteorder("="))  # astype copies: writable
    planes = data.reshape(rows, dt.itemsize, n)
    out = np.empty((rows, n, dt.itemsize), dtype=np.uint8)
    for k in range(dt.itemsize):  # one strided write per plane: ~3x faster than a transpose copy
        out[:, :, k] = planes[:, k, :]
    return out.view(dt).reshape(rows, n).astype(dt.newbyteorder("="), copy=False)


def decode_blob_column(
    col: pa.ChunkedArray | pa.Array, dtype: np.dtype | str, width: int, fill=0
) -> tuple[np.ndarray, np.ndarray]:
    """A blob column of B rows -> (values (B, width), mask (B, width)), padded with `fill`.

    Rows of the same length decode together (one reshape per distinct length, not per row).
    """
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    dt = np.dtype(dtype).newbyteorder("<")
    b = len(arr)
    _, offsets_buf, data_buf = arr.buffers()
    offsets = np.frombuffer(offsets_buf, dtype=np.int32)[arr.offset : arr.offset + b + 1].astype(np.int64)
    data = np.frombuffer(data_buf, dtype=np.uint8) if data_buf is not None else np.zeros(0, np.uint8)
    lengths = np.diff(offsets) // dt.itemsize
    size = width * dt.itemsize
    if b and (lengths == width).all():  # the usual batch: same shape everywhere, back to back
        return _values(data[offsets[0] : offsets[0] + b * size], b, width, dt), np.ones((b, width), dtype=bool)
    out = np.full((b, width), fill, dtype=dt.newbyteorder("="))
    mask = np.zeros((b, width), dtype=bool)
    for n in np.unique(lengths):
        n = int(n)
        if n == 0:
            continue
        if n > width:
            raise ValueError(f"blob of {n} values does not fit width {width}")
        rows = np.flatnonzero(lengths == n)
        starts = offsets[rows]
        idx = starts[:, None] + np.arange(n * dt.itemsize)[None, :]
        out[rows, :n] = _values(data[idx].ravel(), len(rows), n, dt)
        mask[rows, :n] = True
    return out, mask
