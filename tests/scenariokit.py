"""A small, independent Scenario-proto writer for hand-built test fixtures (field numbers as in
waymo_open_dataset/protos/scenario.proto and map.proto; see pipeline/womd/scenario_proto.py)."""

from __future__ import annotations

import struct


def varint(n: int) -> bytes:
    n &= (1 << 64) - 1  # negatives as 10-byte two's complement
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def vfield(field: int, value: int) -> bytes:
    return varint(field << 3) + varint(value)


def dfield(field: int, value: float) -> bytes:
    return varint((field << 3) | 1) + struct.pack("<d", value)


def ffield(field: int, value: float) -> bytes:
    return varint((field << 3) | 5) + struct.pack("<f", value)


def lfield(field: int, payload: bytes) -> bytes:
    return varint((field << 3) | 2) + varint(len(payload)) + payload


def point(x: float, y: float, z: float = 0.0) -> bytes:
    return dfield(1, x) + dfield(2, y) + dfield(3, z)


def state(x=0.0, y=0.0, z=0.0, length=4.5, width=2.0, height=1.5, heading=0.0, vx=0.0, vy=0.0, valid=True) -> bytes:
    """An ObjectState; an invalid one is written the way WOMD writes it (only z and valid = false)."""
    if not valid:
        return dfield(4, z) + vfield(11, 0)
    return (dfield(2, x) + dfield(3, y) + dfield(4, z) + ffield(5, length) + ffield(6, width) + ffield(7, height)
            + ffield(8, heading) + ffield(9, vx) + ffield(10, vy) + vfield(11, 1))  # fmt: skip


def track(object_id: int, object_type: int, states: list[bytes]) -> bytes:
    return vfield(1, object_id) + vfield(2, object_type) + b"".join(lfield(3, s) for s in states)


def lane(points: list[tuple[float, float]], lane_type: int = 2) -> bytes:
    return vfield(2, lane_type) + b"".join(lfield(8, point(*p)) for p in points)


def line(points: list[tuple[float, float]], line_type: int) -> bytes:
    return vfield(1, line_type) + b"".join(lfield(2, point(*p)) for p in points)


def polygon(points: list[tuple[float, float]]) -> bytes:
    return b"".join(lfield(1, point(*p)) for p in points)


def stop_sign(x: float, y: float, lanes: tuple[int, ...] = (1,)) -> bytes:
    return lfield(1, b"".join(varint(v) for v in lanes)) + lfield(2, point(x, y))


KIND = {"lane": 3, "road_line": 4, "road_edge": 5, "stop_sign": 7, "crosswalk": 8, "speed_bump": 9, "driveway": 10}


def map_feature(feature_id: int, kind: str, body: bytes) -> bytes:
    return vfield(1, feature_id) + lfield(KIND[kind], body)


def lane_state(lane_id: int, signal: int, stop: tuple[float, float]) -> bytes:
    return vfield(1, lane_id) + vfield(2, signal) + lfield(3, point(*stop))


def scenario(
    scenario_id: str,
    tracks: list[bytes],
    sdc: int,
    maps: list[bytes],
    dynamic: list[list[bytes]] | None = None,
    predict: list[tuple[int, int]] = (),
    interest: list[int] = (),
    steps: int = 91,
    current: int = 10,
) -> bytes:
    out = b"".join(dfield(1, 0.1 * t) for t in range(steps))  # timestamps_seconds, unpacked as WOMD writes them
    out += b"".join(lfield(2, t) for t in tracks)
    if interest:
        out += lfield(4, b"".join(varint(i) for i in interest))
    out += lfield(5, scenario_id.encode()) + vfield(6, sdc)
    out += b"".join(lfield(7, b"".join(lfield(1, s) for s in step)) for step in (dynamic or []))
    out += b"".join(lfield(8, m) for m in maps)
    out += vfield(10, current)
    out += b"".join(lfield(11, vfield(1, i) + vfield(2, d)) for i, d in predict)
    return out
