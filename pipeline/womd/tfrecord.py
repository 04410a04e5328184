"""TFRecord framing: reader with CRC32C checks, GZIP detection, source expansion, atomic writer.

Record layout (little endian):
    uint64 length | uint32 masked_crc32c(length bytes) | data[length] | uint32 masked_crc32c(data)
with masked(crc) = ((crc >> 15) | (crc << 17)) + 0xA282EAD8 (mod 2^32).

CRC32C comes from `google-crc32c` (hardware-accelerated C; a pure-Python CRC of WOMD's ~1 MB
records would cost more than the whole rest of ingest).
"""

from __future__ import annotations

import enum
import glob
import gzip
import io
import os
import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import google_crc32c

from pipeline.util.input_error import InputError, RecordLocation

_HEADER_BYTES = 12  # uint64 length + uint32 crc
_FOOTER_BYTES = 4  # uint32 crc of the data
_MASK_DELTA = 0xA282EAD8
_GZIP_MAGIC = b"\x1f\x8b"
# Magic bytes of compressions that TFRecord readers do not accept here (name -> prefix).
_OTHER_MAGIC = {
    "zstd": b"\x28\xb5\x2f\xfd",
    "bzip2": b"BZh",
    "xz": b"\xfd7zXZ\x00",
    "lz4": b"\x04\x22\x4d\x18",
    "zip": b"PK\x03\x04",
}
_SHARD_AT = re.compile(r"^(?P<stem>.+)@(?P<count>\d+)$")
_SHARD_NAME = re.compile(r"^(?P<stem>.+)-(?P<index>\d{5})-of-(?P<count>\d{5})$")


class Compression(enum.StrEnum):
    """How a TFRecord file is compressed."""

    AUTO = "auto"
    NONE = "none"
    GZIP = "gzip"


def masked_crc32c(data: bytes | memoryview) -> int:
    """TFRecord's masked CRC32C of `data`."""
    crc = google_crc32c.value(bytes(data))
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def _header_is_valid(header: bytes) -> bool:
    if len(header) < _HEADER_BYTES:
        return False
    (crc,) = struct.unpack("<I", header[8:12])
    return masked_crc32c(header[:8]) == crc


def detect_compression(path: str | Path) -> Compression:
    """NONE or GZIP from the first bytes; InputError for anything else (named when known)."""
    with open(path, "rb") as f:
        head = f.read(_HEADER_BYTES)
    if not head:
        return Compression.NONE  # an empty file holds zero records
    if _header_is_valid(head):
        return Compression.NONE
    if head.startswith(_GZIP_MAGIC):
        return Compression.GZIP
    for name, magic in _OTHER_MAGIC.items():
        if head.startswith(magic):
            raise InputError(
                f"unknown compression ({name}); TFRecords must be uncompressed or GZIP",
                RecordLocation(str(path)),
            )
    raise InputError(
        "unknown compression or not a TFRecord file (first record's length CRC does not match)",
        RecordLocation(str(path), record=0, offset=0),
    )


def _open(path: str | Path, compression: Compression) -> BinaryIO:
    if compression is Compression.AUTO:
        compression = detect_compression(path)
    if compression is Compression.GZIP:
        return gzip.open(path, "rb")  # type: ignore[return-value]
    return open(path, "rb")


@dataclass(frozen=True)
class RecordSpan:
    """One record's position: index in the file and byte offset of its header (uncompressed)."""

    index: int
    offset: int
    length: int


def _read_header(f: BinaryIO, path: str, index: int, offset: int) -> int | None:
    """Length of the record starting at `offset`, or None at a clean end of file."""
    try:
        header = f.read(_HEADER_BYTES)
    except (OSError, EOFError) as exc:  # gzip stream broken or truncated
        raise InputError(f"cannot read record header: {exc}", RecordLocation(path, index, offset)) from None
    if not header:
        return None
    if len(header) < _HEADER_BYTES:
        raise InputError(
            f"truncated file: record header has {len(header)} of {_HEADER_BYTES} bytes",
            RecordLocation(path, index, offset),
        )
    (length,) = struct.unpack("<Q", header[:8])
    (crc,) = struct.unpack("<I", header[8:12])
    if masked_crc32c(header[:8]) != crc:
        raise InputError("CRC mismatch in record length", RecordLocation(path, index, offset))
    return length


def iter_records(
    path: str | Path,
    compression: Compression = Compression.AUTO,
    start: RecordSpan | None = None,
    stop_index: int | None = None,
) -> Iterator[tuple[RecordSpan, bytes]]:
    """Yield (span, data) for each record, verifying both CRCs.

    `start` skips straight to a record found by `scan_records`; `stop_index` ends before that
    record index. Raises InputError (file, record index, byte offset) on truncation or a CRC
    mismatch; the records already yielded are unaffected.
    """
    path = str(path)
    index, offset = (start.index, start.offset) if start is not None else (0, 0)
    with _open(path, compression) as f:
        if offset:
            f.seek(offset)
        while stop_index is None or index < stop_index:
            length = _read_header(f, path, index, offset)
            if length is None:
                return
            try:
                body = f.read(length + _FOOTER_BYTES)
            except (OSError, EOFError) as exc:
                raise InputError(f"cannot read record data: {exc}", RecordLocation(path, index, offset)) from None
            if len(body) < length + _FOOTER_BYTES:
                raise InputError(
                    f"truncated file: record declares {length} data bytes + 4 CRC bytes, file ends after {len(body)}",
                    RecordLocation(path, index, offset),
                )
            data = body[:length]
            (crc,) = struct.unpack("<I", body[length:])
            if masked_crc32c(data) != crc:
                raise InputError("CRC mismatch in record data", RecordLocation(path, index, offset))
            yield RecordSpan(index, offset, length), data
            offset += _HEADER_BYTES + length + _FOOTER_BYTES
            index += 1


def scan_records(
    path: str | Path, compression: Compression = Compression.AUTO
) -> tuple[list[RecordSpan], InputError | None]:
    """Find every record's span by reading headers only (length CRC checked, data skipped).

    Returns the spans of the complete records and the error that ended the scan early
    (truncation or a corrupt length), or None when the file ended cleanly.
    """
    path = str(path)
    spans: list[RecordSpan] = []
    index = offset = 0
    with _open(path, compression) as f:
        end = os.fstat(f.fileno()).st_size if isinstance(f, io.BufferedReader) else None
        while True:
            try:
                length = _read_header(f, path, index, offset)
            except InputError as exc:
                return spans, exc
            if length is None:
                return spans, None
            next_offset = offset + _HEADER_BYTES + length + _FOOTER_BYTES
            if end is not None:
                if next_offset > end:
                    return spans, InputError(
                        f"truncated file: record declares {length} data bytes + 4 CRC bytes, "
                        f"file ends after {end - offset - _HEADER_BYTES}",
                        RecordLocation(path, index, offset),
                    )
                f.seek(next_offset)
            else:
                try:
                    got = len(f.read(length + _FOOTER_BYTES))
                except (OSError, EOFError) as exc:
                    return spans, InputError(f"cannot read record data: {exc}", RecordLocation(path, index, offset))
                if got < length + _FOOTER_BYTES:
                    return spans, InputError(
                        f"truncated file: record declares {length} data bytes + 4 CRC bytes, file ends after {got}",
                        RecordLocation(path, index, offset),
                    )
            spans.append(RecordSpan(index, offset, length))
            index += 1
            offset = next_offset


def expand_sources(sources: list[str]) -> list[Path]:
    """Files named by paths, directories, globs, `name@N` and sharded `name-iiiii-of-nnnnn` names.

    Returns sorted unique paths. InputError if a source matches nothing or a sharded set
    (`-of-N`) is incomplete.
    """
    found: set[Path] = set()
    for src in sources:
        matched: list[Path]
        at = _SHARD_AT.match(os.path.basename(src))
        if at:
            stem = os.path.join(os.path.dirname(src), at["stem"])
            count = int(at["count"])
            matched = [Path(f"{stem}-{i:05d}-of-{count:05d}") for i in range(count)]
            missing = [str(p) for p in matched if not p.is_file()]
            if missing:
                raise InputError(f"sharded source {src}: {len(missing)} of {count} shards missing, e.g. {missing[0]}")
        elif any(ch in src for ch in "*?["):
            matched = [Path(p) for p in glob.glob(src) if os.path.isfile(p)]
        elif os.path.isdir(src):
            matched = [p for p in Path(src).iterdir() if p.is_file() and ".tfrecord" in p.name]
        elif os.path.isfile(src):
            matched = [Path(src)]
        else:
            raise InputError(f"no such file or directory: {src}")
        if not matched:
            raise InputError(f"source matches no TFRecord file: {src}")
        found.update(matched)
    _check_shard_sets(found)
    return sorted(found)


def _check_shard_sets(paths: set[Path]) -> None:
    sets: dict[tuple[str, int], set[int]] = {}
    for p in paths:
        m = _SHARD_NAME.match(str(p))
        if m:
            sets.setdefault((m["stem"], int(m["count"])), set()).add(int(m["index"]))
    for (stem, count), have in sets.items():
        missing = sorted(set(range(count)) - have)
        # A glob that picks a subset on purpose ("-0000[0-4]-of-") is allowed: only a set that
        # claims completeness by covering index 0 and count-1 yet misses one in between is an error.
        if missing and 0 in have and count - 1 in have:
            raise InputError(
                f"incomplete sharded set {stem}-?????-of-{count:05d}: missing index {missing[0]} "
                f"({len(missing)} missing)"
            )


class TFRecordWriter:
    """Write records atomically: to `<path>.tmp-<pid>`, renamed onto `path` by `close()`.

    Use as a context manager; on an exception the temp file is removed and `path` untouched.
    """

    def __init__(self, path: str | Path, compression: Compression = Compression.NONE) -> None:
        if compression is Compression.AUTO:
            raise ValueError("TFRecordWriter needs an explicit compression (none or gzip)")
        self.path = Path(path)
        self._tmp = self.path.with_name(f"{self.path.name}.tmp-{os.getpid()}")
        raw = open(self._tmp, "wb")  # noqa: SIM115 (closed by close()/abort())
        # mtime=0 keeps GZIP output byte-identical across runs.
        self._file: BinaryIO = (
            gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, filename="") if compression is Compression.GZIP else raw  # type: ignore[assignment]
        )
        self._raw = raw
        self.count = 0

    def write(self, data: bytes) -> None:
        length = struct.pack("<Q", len(data))
        self._file.write(length + struct.pack("<I", masked_crc32c(length)))
        self._file.write(data)
        self._file.write(struct.pack("<I", masked_crc32c(data)))
        self.count += 1

    def close(self) -> None:
        if self._file is not self._raw:
            self._file.close()
        self._raw.flush()
        os.fsync(self._raw.fileno())
        self._raw.close()
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        self._raw.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> TFRecordWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def open_records(path: str | Path, compression: Compression = Compression.AUTO) -> BinaryIO:
    """An open binary stream of the file's (decompressed) record bytes, for `read_span`."""
    return _open(path, compression)


def read_span(f: BinaryIO, path: str, span: RecordSpan) -> bytes:
    """The data of the record at `span` (found by `scan_records`), both CRCs verified.

    `f` comes from `open_records`; reading spans in increasing order keeps GZIP seeks cheap.
    """
    where = RecordLocation(path, span.index, span.offset)
    try:
        if f.tell() != span.offset:
            f.seek(span.offset)
        raw = f.read(_HEADER_BYTES + span.length + _FOOTER_BYTES)
    except (OSError, EOFError) as exc:
        raise InputError(f"cannot read record: {exc}", where) from None
    if len(raw) < _HEADER_BYTES + span.length + _FOOTER_BYTES:
        raise InputError("truncated file (changed since it was scanned?)", where)
    (length,) = struct.unpack("<Q", raw[:8])
    (len_crc,) = struct.unpack("<I", raw[8:12])
    if length != span.length or masked_crc32c(raw[:8]) != len_crc:
        raise InputError("CRC mismatch in record length (file changed since it was scanned?)", where)
    data = raw[_HEADER_BYTES : _HEADER_BYTES + length]
    (crc,) = struct.unpack("<I", raw[_HEADER_BYTES + length :])
    if masked_crc32c(data) != crc:
        raise InputError("CRC mismatch in record data", where)
    return data
