"""TFRecord framing: CRC32C masking, writer/reader round trips, corruption errors, source expansion.

The references are independent of google-crc32c: a bitwise CRC32C written here and framings
assembled by hand with `struct`.
"""

from __future__ import annotations

import gzip
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from pipeline.util.input_error import InputError, RecordLocation
from pipeline.womd.tfrecord import (
    Compression,
    RecordSpan,
    TFRecordWriter,
    detect_compression,
    expand_sources,
    iter_records,
    masked_crc32c,
    open_records,
    read_span,
    scan_records,
)
from sim.errors import UserError

MASK32 = 0xFFFFFFFF


def crc32c_py(data: bytes) -> int:
    """Bitwise CRC32C (Castagnoli, reflected polynomial 0x82F63B78)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def mask_py(crc: int) -> int:
    return ((((crc >> 15) | (crc << 17)) & MASK32) + 0xA282EAD8) & MASK32


def frame_py(data: bytes) -> bytes:
    """One TFRecord record framed by hand."""
    length = struct.pack("<Q", len(data))
    return length + struct.pack("<I", mask_py(crc32c_py(length))) + data + struct.pack("<I", mask_py(crc32c_py(data)))


RECORDS = [
    b"",
    b"a",
    b"hello tfrecord",
    bytes(range(256)) * 3,
    np.random.default_rng(0).integers(0, 256, 2000, dtype=np.uint8).tobytes(),
    b"",
    b"\x00" * 17,
]


def _write(path: Path, records: list[bytes], compression: Compression) -> Path:
    with TFRecordWriter(path, compression) as w:
        for r in records:
            w.write(r)
    assert w.count == len(records)
    return path


def _offsets(records: list[bytes]) -> list[int]:
    out, pos = [], 0
    for r in records:
        out.append(pos)
        pos += 12 + len(r) + 4
    return out


# ---------------------------------------------------------------------------------------- CRC


def test_pure_python_crc_matches_known_vector():
    assert crc32c_py(b"123456789") == 0xE3069283
    assert crc32c_py(b"") == 0


def test_masked_crc32c_known_vector():
    crc = 0xE3069283
    expected = (((crc >> 15) | (crc << 17)) + 0xA282EAD8) % 2**32
    assert masked_crc32c(b"123456789") == expected
    assert masked_crc32c(memoryview(b"123456789")) == expected


def test_masked_crc32c_of_zero_bytes_and_random_inputs():
    assert masked_crc32c(b"\x00" * 8) == mask_py(crc32c_py(b"\x00" * 8))
    rng = np.random.default_rng(1)
    for n in [0, 1, 3, 8, 31, 64, 257]:
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert masked_crc32c(data) == mask_py(crc32c_py(data)), n


# -------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("compression", [Compression.NONE, Compression.GZIP])
def test_round_trip(tmp_path, compression):
    path = _write(tmp_path / "r.tfrecord", RECORDS, compression)
    assert detect_compression(path) is compression
    got = list(iter_records(path))
    assert [d for _, d in got] == RECORDS
    expected_spans = [
        RecordSpan(i, off, len(r)) for i, (off, r) in enumerate(zip(_offsets(RECORDS), RECORDS, strict=True))
    ]
    assert [s for s, _ in got] == expected_spans
    # Explicit compression gives the same as AUTO.
    assert [d for _, d in iter_records(path, compression)] == RECORDS
    spans, err = scan_records(path)
    assert err is None
    assert spans == expected_spans


def test_uncompressed_bytes_equal_hand_framing(tmp_path):
    path = _write(tmp_path / "r.tfrecord", RECORDS, Compression.NONE)
    assert path.read_bytes() == b"".join(frame_py(r) for r in RECORDS)


def test_gzip_holds_the_hand_framing_and_is_deterministic(tmp_path):
    a = _write(tmp_path / "a.tfrecord.gz", RECORDS, Compression.GZIP)
    b = _write(tmp_path / "b.tfrecord.gz", RECORDS, Compression.GZIP)
    head = a.read_bytes()[:10]
    assert head[:3] == b"\x1f\x8b\x08"  # gzip magic, deflate
    assert head[3] & 0x08 == 0  # no file name stored (the temp name would leak in)
    assert head[4:8] == b"\x00\x00\x00\x00"  # mtime 0: identical output across runs
    assert a.read_bytes() == b.read_bytes()
    assert gzip.decompress(a.read_bytes()) == b"".join(frame_py(r) for r in RECORDS)


@pytest.mark.parametrize("compression", [Compression.NONE, Compression.GZIP])
def test_start_and_stop_index(tmp_path, compression):
    path = _write(tmp_path / "r.tfrecord", RECORDS, compression)
    spans, _ = scan_records(path)
    got = list(iter_records(path, start=spans[2], stop_index=5))
    assert [s.index for s, _ in got] == [2, 3, 4]
    assert [d for _, d in got] == RECORDS[2:5]
    assert [s for s, _ in got] == spans[2:5]


@pytest.mark.parametrize("compression", [Compression.NONE, Compression.GZIP])
def test_read_span_in_any_order(tmp_path, compression):
    path = _write(tmp_path / "r.tfrecord", RECORDS, compression)
    spans, err = scan_records(path)
    assert err is None
    with open_records(path) as f:
        assert [read_span(f, str(path), s) for s in spans] == RECORDS
        order = [4, 0, 6, 3, 3, 1]
        assert [read_span(f, str(path), spans[i]) for i in order] == [RECORDS[i] for i in order]


def test_writer_rejects_auto(tmp_path):
    with pytest.raises(ValueError):
        TFRecordWriter(tmp_path / "x.tfrecord", Compression.AUTO)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------- atomicity


@pytest.mark.parametrize("compression", [Compression.NONE, Compression.GZIP])
def test_writer_is_atomic_on_exception(tmp_path, compression):
    path = tmp_path / "out.tfrecord"
    with pytest.raises(RuntimeError, match="boom"), TFRecordWriter(path, compression) as w:
        w.write(b"first")
        w.write(b"second" * 100)
        assert not path.exists()  # nothing at the final path before close
        raise RuntimeError("boom")
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []


def test_writer_leaves_existing_file_untouched_on_exception(tmp_path):
    path = tmp_path / "out.tfrecord"
    _write(path, [b"old"], Compression.NONE)
    before = path.read_bytes()
    with pytest.raises(KeyError), TFRecordWriter(path) as w:
        w.write(b"new")
        raise KeyError("x")
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.tfrecord"]


def test_writer_replaces_existing_file_on_success(tmp_path):
    path = tmp_path / "out.tfrecord"
    _write(path, [b"old", b"older"], Compression.NONE)
    _write(path, [b"new"], Compression.NONE)
    assert path.read_bytes() == frame_py(b"new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.tfrecord"]


# ------------------------------------------------------------------------------------ errors

# Three records; the 2nd starts at byte 26, its data at 38..58, its data CRC at 58..62.
BAD_RECORDS = [b"A" * 10, b"B" * 20, b"C" * 30]
SECOND = 26


def _corrupt(kind: str) -> bytes:
    raw = bytearray(b"".join(frame_py(r) for r in BAD_RECORDS))
    assert _offsets(BAD_RECORDS)[1] == SECOND
    if kind == "truncated_header":
        return bytes(raw[: SECOND + 5])
    if kind == "truncated_data":
        return bytes(raw[: SECOND + 12 + 7])
    if kind == "length_flip":
        raw[SECOND + 2] ^= 0x01
        return bytes(raw)
    if kind == "data_flip":
        raw[SECOND + 12 + 3] ^= 0x40
        return bytes(raw)
    raise AssertionError(kind)


def _store(tmp_path: Path, raw: bytes, gz: bool) -> Path:
    path = tmp_path / ("bad.tfrecord.gz" if gz else "bad.tfrecord")
    path.write_bytes(gzip.compress(raw, mtime=0) if gz else raw)
    return path


def _assert_located(exc: InputError, path: Path, record: int, offset: int, reason: str) -> None:
    msg = str(exc)
    assert str(path) in msg
    assert re.search(rf"\brecord {record}\b", msg), msg
    assert re.search(rf"\bbyte offset {offset}\b", msg), msg
    assert reason in msg, msg
    assert exc.location == RecordLocation(str(path), record, offset)
    assert "\n" not in msg


CASES = {
    "truncated_header": "truncated file: record header has 5 of 12 bytes",
    "truncated_data": "truncated file: record declares 20 data bytes + 4 CRC bytes, file ends after 7",
    "length_flip": "CRC mismatch in record length",
    "data_flip": "CRC mismatch in record data",
}


@pytest.mark.parametrize("gz", [False, True], ids=["none", "gzip"])
@pytest.mark.parametrize("kind", list(CASES))
def test_iter_records_errors(tmp_path, kind, gz):
    path = _store(tmp_path, _corrupt(kind), gz)
    assert detect_compression(path) is (Compression.GZIP if gz else Compression.NONE)
    got = []
    with pytest.raises(UserError) as ei:
        for span, data in iter_records(path):
            got.append((span, data))
    assert got == [(RecordSpan(0, 0, 10), BAD_RECORDS[0])]
    _assert_located(ei.value, path, 1, SECOND, CASES[kind])


@pytest.mark.parametrize("gz", [False, True], ids=["none", "gzip"])
@pytest.mark.parametrize("kind", ["truncated_header", "truncated_data", "length_flip"])
def test_scan_records_errors(tmp_path, kind, gz):
    path = _store(tmp_path, _corrupt(kind), gz)
    spans, err = scan_records(path)
    assert spans == [RecordSpan(0, 0, 10)]
    assert isinstance(err, InputError)
    _assert_located(err, path, 1, SECOND, CASES[kind])


@pytest.mark.parametrize("gz", [False, True], ids=["none", "gzip"])
def test_scan_records_skips_data_crc_and_read_span_checks_it(tmp_path, gz):
    path = _store(tmp_path, _corrupt("data_flip"), gz)
    spans, err = scan_records(path)
    assert err is None
    assert spans == [RecordSpan(0, 0, 10), RecordSpan(1, 26, 20), RecordSpan(2, 62, 30)]
    with open_records(path) as f:
        assert read_span(f, str(path), spans[0]) == BAD_RECORDS[0]
        with pytest.raises(UserError) as ei:
            read_span(f, str(path), spans[1])
        _assert_located(ei.value, path, 1, SECOND, "CRC mismatch in record data")
        assert read_span(f, str(path), spans[2]) == BAD_RECORDS[2]


def test_read_span_detects_file_changed_since_scan(tmp_path):
    path = _store(tmp_path, b"".join(frame_py(r) for r in BAD_RECORDS), gz=False)
    spans, err = scan_records(path)
    assert err is None
    # Shorter file: the last span no longer fits.
    path.write_bytes(path.read_bytes()[:-1])
    with open_records(path) as f, pytest.raises(UserError) as ei:
        read_span(f, str(path), spans[2])
    _assert_located(ei.value, path, 2, 62, "truncated file")
    # A span whose length disagrees with the header.
    with open_records(path) as f, pytest.raises(UserError) as ei:
        read_span(f, str(path), RecordSpan(1, 26, 19))
    _assert_located(ei.value, path, 1, 26, "CRC mismatch in record length")


def test_broken_gzip_stream_is_an_input_error(tmp_path):
    rng = np.random.default_rng(3)
    records = [rng.integers(0, 256, 4000, dtype=np.uint8).tobytes() for _ in range(3)]
    good = _write(tmp_path / "good.tfrecord.gz", records, Compression.GZIP).read_bytes()
    path = tmp_path / "cut.tfrecord.gz"
    path.write_bytes(good[: len(good) // 2])
    got = []
    with pytest.raises(UserError) as ei:
        for _, data in iter_records(path):
            got.append(data)
    assert str(path) in str(ei.value)
    assert got == records[: len(got)] and len(got) < 3
    spans, err = scan_records(path)
    assert isinstance(err, InputError) and str(path) in str(err)
    assert len(spans) < 3


# ------------------------------------------------------------------------- detect_compression


def test_detect_zstd(tmp_path):
    path = tmp_path / "z.tfrecord"
    path.write_bytes(b"\x28\xb5\x2f\xfd" + b"\x00" * 40)
    with pytest.raises(UserError, match="zstd") as ei:
        detect_compression(path)
    assert str(path) in str(ei.value)
    with pytest.raises(UserError, match="zstd"):
        list(iter_records(path))


def test_detect_random_bytes(tmp_path):
    raw = np.random.default_rng(5).integers(0, 256, 100, dtype=np.uint8).tobytes()
    assert not raw.startswith(b"\x1f\x8b")
    path = tmp_path / "junk.tfrecord"
    path.write_bytes(raw)
    with pytest.raises(UserError, match="unknown compression") as ei:
        detect_compression(path)
    assert str(path) in str(ei.value)


def test_empty_file(tmp_path):
    path = tmp_path / "empty.tfrecord"
    path.write_bytes(b"")
    assert detect_compression(path) is Compression.NONE
    assert list(iter_records(path)) == []
    assert scan_records(path) == ([], None)


def test_writer_with_no_records_gives_empty_readable_file(tmp_path):
    path = _write(tmp_path / "e.tfrecord", [], Compression.NONE)
    assert path.read_bytes() == b""
    gz = _write(tmp_path / "e.tfrecord.gz", [], Compression.GZIP)
    assert detect_compression(gz) is Compression.GZIP
    assert list(iter_records(gz)) == []
    assert scan_records(gz) == ([], None)


# ---------------------------------------------------------------------------- expand_sources


def _touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(frame_py(b"x"))
    return path


def test_expand_directory_and_glob(tmp_path):
    d = tmp_path / "d"
    a = _touch(d / "b.tfrecord")
    b = _touch(d / "a.tfrecord")
    c = _touch(d / "c.tfrecord.gz")
    (d / "notes.txt").write_text("not a record file")
    _touch(d / "sub" / "deep.tfrecord")  # directories are not walked recursively
    assert expand_sources([str(d)]) == sorted([a, b, c])
    assert expand_sources([str(d / "*.tfrecord")]) == sorted([a, b])
    assert expand_sources([str(d / "?.tfrecord*")]) == sorted([a, b, c])


def test_expand_deduplicates_and_sorts(tmp_path):
    d = tmp_path / "d"
    a = _touch(d / "a.tfrecord")
    b = _touch(d / "b.tfrecord")
    got = expand_sources([str(b), str(d), str(d / "*.tfrecord"), str(a), str(b)])
    assert got == [a, b]


def test_expand_shard_at_spec(tmp_path):
    shards = [_touch(tmp_path / f"train.tfrecord-{i:05d}-of-00003") for i in range(3)]
    _touch(tmp_path / "train.tfrecord-00000-of-00004")  # another set, not named by @3
    assert expand_sources([str(tmp_path / "train.tfrecord@3")]) == shards


def test_expand_incomplete_shard_at_spec(tmp_path):
    _touch(tmp_path / "train.tfrecord-00000-of-00003")
    _touch(tmp_path / "train.tfrecord-00002-of-00003")
    with pytest.raises(UserError, match="1 of 3 shards missing") as ei:
        expand_sources([str(tmp_path / "train.tfrecord@3")])
    assert "train.tfrecord-00001-of-00003" in str(ei.value)


def test_expand_incomplete_sharded_set_by_glob(tmp_path):
    _touch(tmp_path / "s-00000-of-00003")
    _touch(tmp_path / "s-00002-of-00003")
    with pytest.raises(UserError, match=r"incomplete sharded set .* missing index 1 "):
        expand_sources([str(tmp_path / "s-*")])
    # A subset that does not claim completeness (no last index) is allowed.
    (tmp_path / "s-00002-of-00003").unlink()
    _touch(tmp_path / "s-00001-of-00003")
    assert expand_sources([str(tmp_path / "s-*")]) == [tmp_path / "s-00000-of-00003", tmp_path / "s-00001-of-00003"]


def test_expand_missing_sources(tmp_path):
    missing = tmp_path / "nope.tfrecord"
    with pytest.raises(UserError, match="no such file or directory") as ei:
        expand_sources([str(missing)])
    assert str(missing) in str(ei.value)
    with pytest.raises(UserError, match="matches no TFRecord file"):
        expand_sources([str(tmp_path / "*.tfrecord")])
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(UserError, match="matches no TFRecord file"):
        expand_sources([str(tmp_path / "empty_dir")])
