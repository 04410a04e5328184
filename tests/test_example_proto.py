"""tf.train.Example codec against hand-assembled wire format and plain-Python varint references."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from pipeline.womd.example_proto import (
    ExampleDecodeError,
    decode_example,
    decode_varints,
    encode_example,
    encode_varints,
)
from pipeline.womd.tfrecord import iter_records

MASK64 = (1 << 64) - 1
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
WOMD_SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "womd" / "motion_data_one_example.tfrecord"


# ------------------------------------------------------------------- plain-Python references


def ref_varint(value: int) -> bytes:
    """One protobuf varint; negatives as 64-bit two's complement (10 bytes)."""
    u = int(value) & MASK64
    out = bytearray()
    while True:
        low = u & 0x7F
        u >>= 7
        if u:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def ref_encode(values) -> bytes:
    return b"".join(ref_varint(v) for v in values)


def ref_decode(data: bytes) -> list[int]:
    out, cur, shift = [], 0, 0
    for byte in data:
        cur |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            cur &= MASK64
            out.append(cur - (1 << 64) if cur >> 63 else cur)
            cur = shift = 0
    assert shift == 0, "reference: data ends inside a varint"
    return out


def tag(field: int, wire: int) -> bytes:
    return ref_varint((field << 3) | wire)


def ld(field: int, payload: bytes) -> bytes:
    """Length-delimited field."""
    return tag(field, 2) + ref_varint(len(payload)) + payload


def example(*entries: tuple[str, bytes]) -> bytes:
    """Example{features{feature{key, value=Feature bytes}}} built from (key, Feature payload)."""
    features = b"".join(ld(1, ld(1, k.encode()) + ld(2, feat)) for k, feat in entries)
    return ld(1, features)


SPECIAL = [0, 1, 2, 127, 128, 255, 300, 16383, 16384, 2**21 - 1, 2**21, 2**35, 2**56 - 1, 2**56, 2**62, INT64_MAX]
SPECIAL += [-1, -2, -127, -128, -(2**31), -(2**62), INT64_MIN, INT64_MIN + 1]


def _random_int64(rng: np.random.Generator, n: int) -> np.ndarray:
    """A mix of full-range, small and boundary values (every varint width 1..10)."""
    full = rng.integers(INT64_MIN, INT64_MAX, n, dtype=np.int64, endpoint=True)
    bits = rng.integers(0, 64, n)
    sized = (rng.integers(0, 2**62, n, dtype=np.int64) >> (62 - np.minimum(bits, 62))).astype(np.int64)
    small = rng.integers(-3, 200, n, dtype=np.int64)
    pick = rng.integers(0, 3, n)
    return np.where(pick == 0, full, np.where(pick == 1, sized, small))


# ----------------------------------------------------------------------------------- varints


def test_reference_varint_known_bytes():
    assert ref_varint(0) == b"\x00"
    assert ref_varint(1) == b"\x01"
    assert ref_varint(127) == b"\x7f"
    assert ref_varint(128) == b"\x80\x01"
    assert ref_varint(300) == b"\xac\x02"
    assert ref_varint(-1) == b"\xff" * 9 + b"\x01"
    assert ref_decode(b"\xac\x02\xff\xff\xff\xff\xff\xff\xff\xff\xff\x01") == [300, -1]


@pytest.mark.parametrize("seed", range(6))
def test_varints_match_reference(seed):
    rng = np.random.default_rng(seed)
    values = np.concatenate([_random_int64(rng, int(rng.integers(1, 400))), np.array(SPECIAL, dtype=np.int64)])
    rng.shuffle(values)
    encoded = encode_varints(values)
    assert encoded == ref_encode(values.tolist())
    decoded = decode_varints(encoded)
    assert decoded.dtype == np.int64
    assert decoded.tolist() == values.tolist()
    assert decode_varints(memoryview(encoded)).tolist() == values.tolist()


@pytest.mark.parametrize("value", SPECIAL)
def test_single_varint(value):
    arr = np.array([value], dtype=np.int64)
    assert encode_varints(arr) == ref_varint(value)
    assert decode_varints(ref_varint(value)).tolist() == [value]


def test_varints_small_values_and_empty():
    small = np.arange(128, dtype=np.int64)
    assert encode_varints(small) == bytes(range(128))
    assert decode_varints(bytes(range(128))).tolist() == list(range(128))
    assert encode_varints(np.zeros(0, np.int64)) == b""
    out = decode_varints(b"")
    assert out.dtype == np.int64 and out.size == 0


def test_decode_varints_rejects_malformed():
    with pytest.raises(ExampleDecodeError):
        decode_varints(b"\x01\x80")  # ends inside a varint
    with pytest.raises(ExampleDecodeError):
        decode_varints(b"\x80" * 10 + b"\x01")  # 11 bytes


# ------------------------------------------------------------------------- Example round trip


def _features() -> dict:
    return {
        "f": np.array([1.5, -2.25, 0.0, -0.0, np.inf, -np.inf, np.nan, 3.0e38, 1e-45], dtype=np.float32),
        "i": np.array(SPECIAL, dtype=np.int64),
        "b": [b"", b"abc", bytes(range(256))],
        "one_bytes": b"single",
        "empty_f": np.zeros(0, dtype=np.float32),
        "empty_i": np.zeros(0, dtype=np.int64),
        "empty_b": [],
        "flags": np.array([True, False, True]),
        "grid": np.arange(12, dtype=np.int32).reshape(3, 4),
        "f64": np.array([0.1, 1.0 / 3.0]),
        "ü/name": np.array([7], dtype=np.int64),
    }


def test_example_round_trip():
    feats = _features()
    out = decode_example(encode_example(feats))
    assert set(out) == set(feats)
    f = out["f"]
    assert f.kind == "float" and f.value.dtype == np.float32
    assert f.value.view(np.uint32).tolist() == feats["f"].view(np.uint32).tolist()  # bit exact, NaN and -0.0
    assert out["i"].kind == "int64" and out["i"].value.dtype == np.int64
    assert out["i"].value.tolist() == SPECIAL
    assert out["b"].kind == "bytes" and out["b"].value == [b"", b"abc", bytes(range(256))]
    assert out["one_bytes"].kind == "bytes" and out["one_bytes"].value == [b"single"]
    assert out["empty_f"].kind == "float" and len(out["empty_f"]) == 0
    assert out["empty_i"].kind == "int64" and len(out["empty_i"]) == 0 and out["empty_i"].value.dtype == np.int64
    assert out["empty_b"].kind == "bytes" and out["empty_b"].value == []
    assert out["flags"].kind == "int64" and out["flags"].value.tolist() == [1, 0, 1]
    assert out["grid"].kind == "int64" and out["grid"].value.tolist() == list(range(12))
    assert out["f64"].kind == "float"
    assert out["f64"].value.tolist() == np.array([0.1, 1.0 / 3.0], dtype=np.float32).tolist()
    assert out["ü/name"].value.tolist() == [7]
    # Decoded Features re-encode to the same bytes.
    assert encode_example(out) == encode_example(feats)


def test_encode_is_deterministic_and_sorts_keys():
    feats = _features()
    a = encode_example(feats)
    b = encode_example(dict(reversed(list(feats.items()))))
    assert a == b == encode_example(_features())
    assert list(decode_example(a)) == sorted(feats)


def test_encode_matches_hand_built_wire_format():
    # int64_list{value: [1]} packed; float_list{value: [1.0]} packed; bytes_list{value: ["hi"]}.
    assert encode_example({"a": np.array([1], dtype=np.int64)}) == bytes.fromhex("0a0c0a0a0a01611205" + "1a030a0101")
    assert encode_example({"x": np.array([1.0], dtype=np.float32)}) == bytes.fromhex(
        "0a0f0a0d0a01781208" + "12060a040000803f"
    )
    assert encode_example({"s": [b"hi"]}) == bytes.fromhex("0a0d0a0b0a01731206" + "0a040a026869")
    # Several keys, multi-byte varints and lengths, built with the reference helpers.
    ints = [300, -1, 0]
    floats = [0.5, -4.0]
    got = encode_example({"z": np.array(ints), "m": np.array(floats, dtype=np.float32), "k": [b"u", b"vw"]})
    want = example(
        ("k", ld(1, ld(1, b"u") + ld(1, b"vw"))),
        ("m", ld(2, ld(1, struct.pack("<2f", *floats)))),
        ("z", ld(3, ld(1, ref_encode(ints)))),
    )
    assert got == want


def test_encode_rejects_unsupported_dtype():
    with pytest.raises(TypeError):
        encode_example({"c": np.array([1 + 2j])})


# ----------------------------------------------------------------------------- unpacked fields


def test_unpacked_repeated_fields_decode_like_packed():
    floats = [1.5, -2.0, 3.25, 0.0, 1e30]
    ints = [0, 1, 127, 128, 300, -1, INT64_MIN, INT64_MAX, 2**40]
    blobs = [b"x", b"", b"yz"]
    unpacked_f = b"".join(tag(1, 5) + struct.pack("<f", v) for v in floats)
    unpacked_i = b"".join(tag(1, 0) + ref_varint(v) for v in ints)
    buf = example(
        ("f", ld(2, unpacked_f)),
        ("i", ld(3, unpacked_i)),
        ("b", ld(1, b"".join(ld(1, v) for v in blobs))),
    )
    out = decode_example(buf)
    packed = decode_example(encode_example({"f": np.array(floats, dtype=np.float32), "i": np.array(ints), "b": blobs}))
    assert set(out) == set(packed) == {"f", "i", "b"}
    for key in ("f", "i"):
        assert out[key].kind == packed[key].kind
        assert out[key].value.dtype == packed[key].value.dtype
        assert out[key].value.tolist() == packed[key].value.tolist()
    assert out["f"].value.tolist() == np.array(floats, dtype=np.float32).tolist()
    assert out["i"].value.tolist() == ints
    assert out["b"].value == packed["b"].value == blobs


def test_mixed_packed_and_unpacked_chunks_concatenate_in_order():
    f_payload = (
        tag(1, 5) + struct.pack("<f", 1.0) + ld(1, struct.pack("<2f", 2.0, 3.0)) + tag(1, 5) + struct.pack("<f", 4.0)
    )
    i_payload = ld(1, ref_encode([5, -6])) + tag(1, 0) + ref_varint(7) + ld(1, ref_encode([8]))
    out = decode_example(example(("f", ld(2, f_payload)), ("i", ld(3, i_payload))))
    assert out["f"].value.tolist() == [1.0, 2.0, 3.0, 4.0]
    assert out["i"].value.tolist() == [5, -6, 7, 8]


def test_map_entry_with_value_before_key():
    entry = ld(2, ld(3, ld(1, ref_encode([42])))) + ld(1, b"late_key")
    out = decode_example(ld(1, ld(1, entry)))
    assert list(out) == ["late_key"]
    assert out["late_key"].kind == "int64" and out["late_key"].value.tolist() == [42]


def test_unpacked_oversized_varint_is_a_decode_error_or_wraps_like_packed():
    """A 10-byte varint whose last byte is > 1 encodes a value >= 2**64.

    Packed or unpacked, the decoder keeps the low 64 bits (like protobuf parsers).
    """
    big = b"\xff" * 9 + b"\x7f"
    packed = decode_example(example(("k", ld(3, ld(1, big)))))
    assert packed["k"].value.tolist() == [-1]
    unpacked = example(("k", ld(3, tag(1, 0) + big)))
    assert decode_example(unpacked)["k"].value.tolist() == [-1]


# ----------------------------------------------------------------------------- not an Example


def test_garbage_is_rejected():
    for junk in [b"\xff\xff\xff", b"\x0a", b"\x0a\x05abc", b"hello world", b"\x08\x01", b"\x0b\x00"]:
        with pytest.raises(ExampleDecodeError):
            decode_example(junk)


def test_every_truncation_of_a_valid_example_is_rejected():
    buf = encode_example({"a": np.array([1.0, 2.0], dtype=np.float32), "bb": np.array([300, -1]), "c": [b"xyz"]})
    assert decode_example(buf)  # the whole is valid
    for cut in range(1, len(buf)):
        with pytest.raises(ExampleDecodeError):
            decode_example(buf[:cut])


def test_malformed_lists_are_rejected():
    bad = [
        example(("f", ld(2, ld(1, b"\x00\x00\x80")))),  # packed floats, 3 bytes
        example(("f", ld(2, tag(1, 1) + b"\x00" * 8))),  # float list value as fixed64
        example(("i", ld(3, tag(1, 5) + b"\x00" * 4))),  # int64 list value as fixed32
        example(("i", ld(3, ld(1, b"\x80")))),  # packed varints end inside a varint
        example(("f", tag(4, 2) + b"\x00")),  # unknown Feature kind
        ld(1, ld(1, ld(2, ld(3, b"")))),  # map entry without a key
        ld(1, ld(1, ld(1, b"\xff\xfe") + ld(2, ld(3, b"")))),  # key not UTF-8
    ]
    for buf in bad:
        with pytest.raises(ExampleDecodeError):
            decode_example(buf)


# ---------------------------------------------------------------------------- real WOMD sample


def test_womd_sample_re_encodes_bit_for_bit():
    if not WOMD_SAMPLE.is_file():
        pytest.skip(f"real WOMD sample not found at {WOMD_SAMPLE} (it lives in ../shared, outside a user's clone)")
    records = list(iter_records(WOMD_SAMPLE))
    assert len(records) == 1
    raw = records[0][1]
    ex = decode_example(raw)
    assert encode_example(ex) == raw
    assert ex["scenario/id"].kind == "bytes"
    assert ex["scenario/id"].value == [b"a3bb37c25ce56418"]
    assert len(ex["state/id"]) == 128
    assert len(ex["roadgraph_samples/id"]) == 20000
    assert ex["roadgraph_samples/id"].kind == "int64"


def test_empty_example_round_trips():
    assert decode_example(encode_example({})) == {}
