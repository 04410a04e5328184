"""tf.train.Example wire-format codec without TensorFlow or generated protobuf classes.

    Example  { Features features = 1; }
    Features { map<string, Feature> feature = 1; }      # map entry: key = 1, value = 2
    Feature  { oneof kind { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
    BytesList{ repeated bytes value = 1; }   FloatList{ repeated float value = 1; }
    Int64List{ repeated int64 value = 1; }

Packed float lists decode straight into numpy (`frombuffer`); packed int64 lists (varints)
decode and encode with vectorised numpy, so a WOMD record (~80k int64 values) costs a few
milliseconds. Unpacked repeated fields are accepted too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Wire types.
_VARINT, _I64, _LEN, _I32 = 0, 1, 2, 5
_MAX_SHIFT = 7 * np.arange(10, dtype=np.uint64)


class ExampleDecodeError(ValueError):
    """The bytes are not a well-formed tf.train.Example (message says where)."""


@dataclass(frozen=True)
class Feature:
    """One decoded feature: `kind` is 'bytes', 'float' or 'int64'; `value` a numpy array or list."""

    kind: str
    value: np.ndarray | list[bytes]

    def __len__(self) -> int:
        return len(self.value)


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise ExampleDecodeError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ExampleDecodeError("varint longer than 10 bytes")


def _fields(buf: bytes, start: int, end: int):
    """Yield (field_number, wire_type, value_or_(start, end)) for a message in buf[start:end]."""
    pos = start
    while pos < end:
        tag, pos = _varint(buf, pos)
        field, wire = tag >> 3, tag & 7
        if field == 0:
            raise ExampleDecodeError("field number 0")
        if wire == _VARINT:
            value, pos = _varint(buf, pos)
            yield field, wire, value
        elif wire == _LEN:
            length, pos = _varint(buf, pos)
            if pos + length > end:
                raise ExampleDecodeError(f"length-delimited field {field} runs past its message")
            yield field, wire, (pos, pos + length)
            pos += length
        elif wire == _I32:
            if pos + 4 > end:
                raise ExampleDecodeError("truncated fixed32")
            yield field, wire, (pos, pos + 4)
            pos += 4
        elif wire == _I64:
            if pos + 8 > end:
                raise ExampleDecodeError("truncated fixed64")
            yield field, wire, (pos, pos + 8)
            pos += 8
        else:
            raise ExampleDecodeError(f"unsupported wire type {wire} for field {field}")
    if pos != end:
        raise ExampleDecodeError("message runs past its end")


# The field reader is shared with the Scenario decoder (pipeline/womd/scenario_proto.py).
iter_fields = _fields
read_varint = _varint


def decode_varints(data: bytes | memoryview) -> np.ndarray:
    """Packed varints -> int64 array (two's complement for negatives), vectorised."""
    b = np.frombuffer(data, dtype=np.uint8)
    if b.size == 0:
        return np.zeros(0, dtype=np.int64)
    if not (b[-1] & 0x80) == 0:
        raise ExampleDecodeError("packed varints end inside a varint")
    is_last = (b & 0x80) == 0
    if is_last.all():
        return b.astype(np.int64)
    ends = np.flatnonzero(is_last)
    starts = np.empty_like(ends)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    width = ends - starts + 1
    if width.max() > 10:
        raise ExampleDecodeError("varint longer than 10 bytes")
    pos = np.arange(b.size) - np.repeat(starts, width)
    parts = (b & 0x7F).astype(np.uint64) << _MAX_SHIFT[pos]
    return np.add.reduceat(parts, starts).view(np.int64)


def encode_varints(values: np.ndarray) -> bytes:
    """int64 array -> packed varints (negatives as 10-byte two's complement), vectorised."""
    u = np.ascontiguousarray(values, dtype=np.int64).view(np.uint64)
    if u.size == 0:
        return b""
    if (u < 0x80).all():
        return u.astype(np.uint8).tobytes()
    width = np.ones(u.shape, dtype=np.int64)
    for k in range(1, 10):
        width += (u >> np.uint64(7 * k)) > 0
    owner = np.repeat(np.arange(u.size), width)
    pos = np.arange(int(width.sum())) - np.repeat(np.cumsum(width) - width, width)
    out = ((u[owner] >> _MAX_SHIFT[pos]) & np.uint64(0x7F)).astype(np.uint8)
    out[pos < width[owner] - 1] |= 0x80
    return out.tobytes()


def _decode_list(buf: bytes, start: int, end: int, kind: str) -> np.ndarray | list[bytes]:
    if kind == "bytes":
        return [buf[s:e] for field, wire, (s, e) in _fields(buf, start, end) if field == 1 and wire == _LEN]
    chunks: list[np.ndarray] = []
    for field, wire, value in _fields(buf, start, end):
        if field != 1:
            continue
        if kind == "float":
            if wire == _LEN:
                s, e = value
                if (e - s) % 4:
                    raise ExampleDecodeError("packed float list length is not a multiple of 4")
                chunks.append(np.frombuffer(buf, dtype="<f4", count=(e - s) // 4, offset=s))
            elif wire == _I32:
                chunks.append(np.frombuffer(buf, dtype="<f4", count=1, offset=value[0]))
            else:
                raise ExampleDecodeError(f"float list value has wire type {wire}")
        else:
            if wire == _LEN:
                s, e = value
                chunks.append(decode_varints(memoryview(buf)[s:e]))
            elif wire == _VARINT:
                # Keep the low 64 bits, as protobuf (and the packed path) do.
                chunks.append(np.array([value & 0xFFFFFFFFFFFFFFFF], dtype=np.uint64).view(np.int64))
            else:
                raise ExampleDecodeError(f"int64 list value has wire type {wire}")
    dtype = np.float32 if kind == "float" else np.int64
    if not chunks:
        return np.zeros(0, dtype=dtype)
    out = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
    return out.astype(dtype, copy=False)


_KINDS = {1: "bytes", 2: "float", 3: "int64"}


def decode_example(buf: bytes) -> dict[str, Feature]:
    """Decode a serialized tf.train.Example into {feature name: Feature}.

    Raises ExampleDecodeError when the bytes are not an Example.
    """
    features: dict[str, Feature] = {}
    try:
        for field, wire, span in _fields(buf, 0, len(buf)):
            if field != 1 or wire != _LEN:
                raise ExampleDecodeError(f"unexpected top-level field {field} (wire type {wire})")
            for efield, ewire, espan in _fields(buf, *span):
                if efield != 1 or ewire != _LEN:
                    raise ExampleDecodeError(f"unexpected Features field {efield} (wire type {ewire})")
                key: str | None = None
                feature: Feature | None = None
                for mfield, mwire, mspan in _fields(buf, *espan):
                    if mfield == 1 and mwire == _LEN:
                        key = buf[mspan[0] : mspan[1]].decode("utf-8")
                    elif mfield == 2 and mwire == _LEN:
                        feature = Feature("float", np.zeros(0, np.float32))  # empty Feature
                        for ffield, fwire, fspan in _fields(buf, *mspan):
                            if ffield not in _KINDS or fwire != _LEN:
                                raise ExampleDecodeError(f"unexpected Feature field {ffield}")
                            kind = _KINDS[ffield]
                            feature = Feature(kind, _decode_list(buf, *fspan, kind))
                if key is None:
                    raise ExampleDecodeError("feature map entry without a key")
                features[key] = feature if feature is not None else Feature("float", np.zeros(0, np.float32))
    except UnicodeDecodeError:
        raise ExampleDecodeError("feature name is not UTF-8") from None
    except ExampleDecodeError:
        raise
    except (IndexError, ValueError) as exc:
        raise ExampleDecodeError(str(exc)) from None
    return features


def _uvarint(n: int) -> bytes:
    """One non-negative varint (tags and lengths; numpy per scalar would cost more than the data)."""
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _len_field(field: int, payload: bytes) -> bytes:
    return _uvarint((field << 3) | _LEN) + _uvarint(len(payload)) + payload


def encode_example(features: dict[str, np.ndarray | list[bytes] | bytes | Feature]) -> bytes:
    """Serialize {name: values} as a tf.train.Example with packed lists, keys sorted.

    float arrays -> float_list, integer/bool arrays -> int64_list, bytes or list of bytes ->
    bytes_list. Deterministic: the same input gives the same bytes.
    """
    entries = []
    for key in sorted(features):
        value = features[key]
        if isinstance(value, Feature):
            value = value.value
        if isinstance(value, bytes):
            value = [value]
        if isinstance(value, list):
            inner = b"".join(_len_field(1, v) for v in value)
            feature = _len_field(1, inner)
        else:
            arr = np.asarray(value)
            if arr.dtype.kind == "f":
                packed = arr.astype("<f4").tobytes()
                feature = _len_field(2, _len_field(1, packed) if packed else b"")
            elif arr.dtype.kind in "iub":
                packed = encode_varints(arr.astype(np.int64).ravel())
                feature = _len_field(3, _len_field(1, packed) if packed else b"")
            else:
                raise TypeError(f"feature {key}: unsupported dtype {arr.dtype}")
        entries.append(_len_field(1, _len_field(1, key.encode("utf-8")) + _len_field(2, feature)))
    return _len_field(1, b"".join(entries))
