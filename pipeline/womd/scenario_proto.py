"""WOMD Scenario protos -> `WomdScenario` in WOMD's tf.Example conventions, without TensorFlow.

The wire layout read here (field numbers of waymo_open_dataset/protos/scenario.proto, map.proto):

    Scenario        { timestamps_seconds = 1 (repeated double); tracks = 2; objects_of_interest = 4
                      (repeated int32 object ids); scenario_id = 5; sdc_track_index = 6;
                      dynamic_map_states = 7; map_features = 8; current_time_index = 10;
                      tracks_to_predict = 11 }
    Track           { id = 1 (int32); object_type = 2; states = 3 }
    ObjectState     { center_x/y/z = 2/3/4 (double); length/width/height = 5/6/7; heading = 8;
                      velocity_x/y = 9/10 (float); valid = 11 (bool) }
    RequiredPrediction { track_index = 1; difficulty = 2 }
    DynamicMapState { lane_states = 1: { lane = 1 (int64); state = 2; stop_point = 3 (MapPoint) } }
    MapFeature      { id = 1 (int64); one of lane = 3, road_line = 4, road_edge = 5, stop_sign = 7,
                      crosswalk = 8, speed_bump = 9, driveway = 10 }
    LaneCenter      { type = 2; polyline = 8 }     RoadLine, RoadEdge { type = 1; polyline = 2 }
    StopSign        { position = 2 }               Crosswalk, SpeedBump, Driveway { polygon = 1 }
    MapPoint        { x = 1; y = 2; z = 3 (double) }

The conversion (docs/store.md, "Scenario protos"):
- Object slots in WOMD's tf.Example order: tracks to predict (in their listed order), the SDC,
  objects of interest, then the rest by distance to the SDC at the current step (objects invalid
  then go last, in track order); at most `max_objects` slots, the rest dropped from the end.
  Empty slots and invalid steps hold -1 everywhere, as in WOMD's tf.Examples.
- x, y, z are the doubles rounded to float32; bbox_yaw = heading; speed = ‖(vx, vy)‖ and
  vel_yaw = atan2(vy, vx), computed in float64 from the float32 velocities; timestamps are
  round(seconds × 1e6) µs.
- Roadgraph points: every map feature in record order, polyline points as recorded (WOMD
  samples them every ~0.5 m), polygons (crosswalk 18, speed bump 19, driveway 20) as their closed
  ring sampled every <= `polygon_spacing` m, a stop sign (17) as one point. Types: lane 0-3 as
  the lane type, road line type k -> 5 + k (5 unknown, 6-13), road edge type k -> 14 + k. `dir`
  is the unit vector to the next point of the same feature, (0, 0, 0) at its last point; `id` is
  the feature id. Fitting to a store's capacity happens afterwards (pipeline/womd/capacity.py).
- Traffic lights: at each step the first `max_traffic_lights` lane states in record order; id =
  the controlled lane, state as recorded (the enums agree), x/y/z the stop point.

Record-level problems raise InputError naming the Scenario field ("tracks[3].states").
"""

from __future__ import annotations

import numpy as np

from pipeline.util.input_error import InputError
from pipeline.womd.example_proto import ExampleDecodeError, decode_varints, iter_fields, read_varint
from pipeline.womd.features import WomdScenario
from sim.scenario import CURRENT_STEP, NUM_STEPS, RoadType

_VARINT, _I64, _LEN, _I32 = 0, 1, 2, 5
_VARINT_SHIFTS = 7 * np.arange(10, dtype=np.uint64)
MAX_OBJECTS = 128
MAX_TRAFFIC_LIGHTS = 16
POLYGON_SPACING = 0.5  # m
_POLYGON_TYPES = {8: RoadType.CROSSWALK, 9: RoadType.SPEED_BUMP, 10: RoadType.DRIVEWAY}
_LINE_TYPE_BASE = {4: 5, 5: 14}  # road line k -> 5 + k; road edge k -> 14 + k
_POLYLINE_FIELD = {3: 8, 4: 2, 5: 2}  # MapFeature kind -> its polyline's field number
_TYPE_FIELD = {3: 2, 4: 1, 5: 1}
_SCENARIO_ONLY_FIELDS = frozenset({2, 4, 5, 6, 7, 8, 10, 11})


def is_scenario_proto(buf: bytes) -> bool:
    """True when the record's top-level fields are a Scenario's: a tf.Example has one field, 1
    length-delimited; a Scenario starts with its timestamps (field 1 as doubles) and has tracks
    (2) and an id (5). A record damaged after a Scenario field is still a (bad) Scenario."""
    try:
        for field, wire, _ in iter_fields(buf, 0, len(buf)):
            if field in _SCENARIO_ONLY_FIELDS or (field == 1 and wire == _I64):
                return True
    except ExampleDecodeError:
        return False
    return False


# --------------------------------------------------------------------------------------- wire


def _read_field(buf: bytes, pos: int, end: int) -> tuple[int, int, int | tuple[int, int], int]:
    """One field at `pos`: (number, wire type, varint value or (start, end) span, next position)."""
    tag = buf[pos]
    if tag < 0x80:  # one-byte tags and lengths are the rule: skip the general varint reader
        pos += 1
    else:
        tag, pos = read_varint(buf, pos)
    field, wire = tag >> 3, tag & 7
    if wire == _VARINT:
        if pos < end and buf[pos] < 0x80:
            return field, wire, buf[pos], pos + 1
        value, pos = read_varint(buf, pos)
        return field, wire, value, pos
    if wire == _LEN:
        length = buf[pos] if pos < end else 0x80
        if length < 0x80:
            pos += 1
        else:
            length, pos = read_varint(buf, pos)
        span = (pos, pos + length)
    elif wire == _I64:
        span = (pos, pos + 8)
    elif wire == _I32:
        span = (pos, pos + 4)
    else:
        raise ExampleDecodeError(f"unsupported wire type {wire} for field {field}")
    if span[1] > end:
        raise ExampleDecodeError(f"field {field} runs past its message")
    return field, wire, span, span[1]


Runs = list[tuple[int, int, int]]  # (first entry's payload start, entries, payload bytes each)


_ONE_BYTE = [bytes([i]) for i in range(256)]
_RUN_LOOKAHEAD = 256  # entries compared per strided slice: bounds the work of one step


def _message(buf: bytes, start: int, end: int, repeated: int) -> tuple[dict, Runs]:
    """Fields of one message; the length-delimited `repeated` field is returned as runs.

    Returns ({field: [(wire, value)]} of the other fields, runs of `repeated`'s entries in record
    order; expand them with `_expand`). Consecutive entries of one length (a track's valid states,
    its invalid ones, a polyline's points) are stepped over with strided byte slices: their tag
    and length bytes repeat every length + 2 bytes. Everything else is read field by field.
    """
    tag = (repeated << 3) | _LEN  # a one-byte tag: repeated < 16
    tag_byte = _ONE_BYTE[tag]
    other: dict[int, list] = {}
    runs: Runs = []
    pos = start
    while pos < end:
        if buf[pos] == tag and pos + 1 < end and buf[pos + 1] < 0x80:
            length = buf[pos + 1]
            stride = length + 2
            if pos + stride > end:
                raise ExampleDecodeError(f"field {repeated} runs past its message")
            n = min((end - pos) // stride, _RUN_LOOKAHEAD)
            k = 1
            if n > 1:
                # Leading entries whose tag and length bytes repeat every `stride` bytes.
                stop = pos + n * stride
                tags, sizes = buf[pos:stop:stride], buf[pos + 1 : stop : stride]
                k = min(n - len(tags.lstrip(tag_byte)), n - len(sizes.lstrip(_ONE_BYTE[length])))
            runs.append((pos + 2, k, length))
            pos += k * stride
            continue
        field, wire, value, pos = _read_field(buf, pos, end)
        if field == repeated and wire == _LEN:
            runs.append((value[0], 1, value[1] - value[0]))
        else:
            other.setdefault(field, []).append((wire, value))
    if pos != end:
        raise ExampleDecodeError("message runs past its end")
    return other, runs


def _count(runs: Runs) -> int:
    return sum(r[1] for r in runs)


def _expand(runs: Runs) -> tuple[np.ndarray, np.ndarray]:
    """Runs -> (starts (N,), lengths (N,)) int64 of every entry (entries of a run are size + 2 apart)."""
    if not runs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    table = np.array(runs, dtype=np.int64)  # (R, 3)
    first, count, size = table[:, 0], table[:, 1], table[:, 2]
    if (count == 1).all():
        return first, size
    index = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    lengths = np.repeat(size, count)
    return np.repeat(first, count) + index * (lengths + 2), lengths


def _same_layout(
    buf: bytes, starts: np.ndarray, length: int
) -> tuple[np.ndarray, list[tuple[int, int, int, int]], np.ndarray | None]:
    """Entries of one length that share the first entry's field layout, vectorised.

    Returns (mask (N,) of the entries that match, layout [(field, wire, value offset, width)],
    the entries' bytes (N, length) uint8, None when nothing matches):
    the one-byte tags agree, the length bytes of sub-messages agree, and each varint has its
    continuation bits where the first entry has them.
    """
    layout, fixed_bytes, pos, first = [], [], 0, int(starts[0])
    continued: list[int] = []  # offsets whose byte must have the continuation bit (varints)
    ends: list[int] = []  # offsets whose byte must not (a varint's last byte)
    nothing = np.zeros(len(starts), bool), [], None
    while pos < length:
        field, wire, value, nxt = _read_field(buf, first + pos, first + length)
        if field > 15:
            return nothing  # a two-byte tag: not vectorised
        fixed_bytes.append(pos)
        if wire == _VARINT:
            value_at, width = pos + 1, nxt - first - pos - 1
            continued.extend(range(value_at, value_at + width - 1))
            ends.append(value_at + width - 1)
        else:
            value_at, width = value[0] - first, value[1] - value[0]
            fixed_bytes.extend(range(pos + 1, value_at))  # a sub-message's length bytes
        layout.append((field, wire, value_at, width))
        pos = nxt - first
    rows = _rows(buf, starts, length)
    ok = (rows[:, fixed_bytes] == rows[0, fixed_bytes]).all(axis=1)
    ok &= (rows[:, continued] >= 0x80).all(axis=1) & (rows[:, ends] < 0x80).all(axis=1)
    return ok, layout, rows


def _varint_column(rows: np.ndarray, at: int, width: int) -> np.ndarray:
    """(N,) int64 of varints `width` bytes long at column `at` of rows (N, size) uint8."""
    parts = (rows[:, at : at + width] & 0x7F).astype(np.uint64) << _VARINT_SHIFTS[:width]
    return parts.sum(axis=1, dtype=np.uint64).view(np.int64)


def _decode_fixed(
    buf: bytes,
    starts: np.ndarray,
    lengths: np.ndarray,
    columns: dict[int, tuple[int, str]],
    out: np.ndarray,
    nested: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Decode scalar fields of N messages into out[:, column]: columns = {field: (column, dtype)};
    dtype "" is a varint. Unset fields keep out's value (protobuf's default).

    Messages are grouped by length; a group whose entries share one field layout is decoded with
    numpy, anything else field by field. Returns the (start, length) of each message's `nested`
    sub-message field, (-1, 0) where it has none."""
    sub_starts, sub_lengths = np.full(len(starts), -1, np.int64), np.zeros(len(starts), np.int64)
    left = np.ones(len(starts), bool)
    for length in np.unique(lengths):
        take = np.flatnonzero(lengths == length)
        ok, layout, rows = _same_layout(buf, starts[take], int(length))
        if not ok.any():
            continue
        if not ok.all():
            take, rows = take[ok], rows[ok]
        fixed: dict[str, list[tuple[int, int]]] = {}  # dtype -> [(column, byte offset)]
        for field, wire, at, width in layout:
            if field == nested and wire == _LEN:
                sub_starts[take], sub_lengths[take] = starts[take] + at, width
            if field not in columns:
                continue
            col, dtype = columns[field]
            if wire == _VARINT and not dtype:
                out[take, col] = _varint_column(rows, at, width)
            elif wire in (_I64, _I32) and dtype and np.dtype(dtype).itemsize == width:
                fixed.setdefault(dtype, []).append((col, at))
        for dtype, spots in fixed.items():  # every column of one dtype in one gather
            cols, at = np.array(spots).T
            width = np.dtype(dtype).itemsize
            picked = np.ascontiguousarray(rows[:, (at[:, None] + np.arange(width)).ravel()])  # (n, cols * width)
            values = picked.view(dtype).astype(out.dtype, copy=False)  # (n, columns)
            if len(take) == len(out):
                out[:, cols] = values
            else:
                out[take[:, None], cols] = values
        left[take] = False
    for i in np.flatnonzero(left):
        s, e = int(starts[i]), int(starts[i] + lengths[i])
        for field, wire, value in iter_fields(buf, s, e):
            if field == nested and wire == _LEN:
                sub_starts[i], sub_lengths[i] = value[0], value[1] - value[0]
            if field not in columns:
                continue
            col, dtype = columns[field]
            if wire == _VARINT and not dtype:
                out[i, col] = np.array([value], dtype=np.uint64).view(np.int64)[0]
            elif wire in (_I64, _I32) and dtype and np.dtype(dtype).itemsize == value[1] - value[0]:
                out[i, col] = _fixed(buf, value, dtype)
    return sub_starts, sub_lengths


def _scalar(other: dict, field: int, default: int = 0) -> int:
    """The last varint value of `field` (protobuf's rule for a repeated scalar), else default."""
    values = [v for w, v in other.get(field, []) if w == _VARINT]
    return values[-1] if values else default


def _signed32(value: int) -> int:
    """An int32 / enum varint (negatives are 10-byte two's complement) as a Python int."""
    value &= 0xFFFFFFFFFFFFFFFF
    return value - (1 << 64) if value >= 1 << 63 else value


def _fixed(buf: bytes, span: tuple[int, int], dtype: str) -> float:
    return float(np.frombuffer(buf, dtype=dtype, count=1, offset=span[0])[0])


def _finite32(values: np.ndarray) -> np.ndarray:
    """Elementwise: finite once rounded to float32 (a double beyond float32's range is not)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.isfinite(values.astype(np.float32))


def _rows(buf: bytes, starts: np.ndarray, size: int) -> np.ndarray:
    """(N, size) uint8: the bytes of N entries that all have `size` bytes."""
    windows = np.lib.stride_tricks.sliding_window_view(np.frombuffer(buf, dtype=np.uint8), size)
    return windows[starts]


# ------------------------------------------------------------------------------ map points


_POINT_COLUMNS = {1: (0, "<f8"), 2: (1, "<f8"), 3: (2, "<f8")}
# ObjectState -> x y z length width height heading vx vy valid.
_STATE_COLUMNS = {2: (0, "<f8"), 3: (1, "<f8"), 4: (2, "<f8"), 5: (3, "<f4"), 6: (4, "<f4"), 7: (5, "<f4"),
                  8: (6, "<f4"), 9: (7, "<f4"), 10: (8, "<f4"), 11: (9, "")}  # fmt: skip


def _points(buf: bytes, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """MapPoint messages -> (N, 3) float64; unset coordinates are 0 (protobuf's default)."""
    out = np.zeros((len(starts), 3))
    _decode_fixed(buf, starts, lengths, _POINT_COLUMNS, out)
    return out


MAX_RING_POINTS = 100_000  # a polygon asking for more is an error, not a reason to run out of memory


def _ring(points: np.ndarray, spacing: float, where: str) -> np.ndarray:
    """A polygon's closed boundary (N, 3) sampled every <= `spacing` m, first point repeated last."""
    if len(points) < 2:
        return points
    closed = np.concatenate([points, points[:1]])
    seg = np.linalg.norm(np.diff(closed[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if seg.sum() / spacing > MAX_RING_POINTS:
        raise InputError(f"polygon perimeter {seg.sum():.0f} m would need more than {MAX_RING_POINTS} points",
                         feature=where)  # fmt: skip
    counts = np.maximum(1, np.ceil(seg / spacing).astype(np.int64))
    # Each edge k contributes its start vertex and counts[k] - 1 interior points; then the close.
    edge = np.repeat(np.arange(len(seg)), counts)
    frac = (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)) / counts[edge]
    t = np.concatenate([s[edge] + frac * seg[edge], [s[-1]]])
    return np.column_stack([np.interp(t, s, closed[:, k]) for k in range(3)])


def directions(xyz: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(R, 3) float32 unit vectors to the next point of the same polyline; (0, 0, 0) at the last."""
    out = np.zeros((len(xyz), 3), dtype=np.float32)
    if len(xyz) < 2:
        return out
    diff = np.diff(xyz.astype(np.float64), axis=0)  # (R - 1, 3), in place from here on
    norm = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    keep = (ids[1:] == ids[:-1]) & (norm > 0)
    norm[~keep] = 1.0
    diff /= norm[:, None]
    diff[~keep] = 0.0
    out[:-1] = diff
    return out


def _map_feature(buf: bytes, span: tuple[int, int], index: int) -> tuple[int, int, int, Runs] | None:
    """(id, MapFeature kind, roadgraph type, runs of its points) of one MapFeature; None for a
    feature of a kind without points."""
    feature_id, kind, body = 0, None, None
    pos, end = span
    while pos < end:
        field, wire, value, pos = _read_field(buf, pos, end)
        if field == 1 and wire == _VARINT:
            feature_id = value - (1 << 64) if value >= 1 << 63 else value
        elif wire == _LEN and field in (3, 4, 5, 7, 8, 9, 10):
            kind, body = field, value
    if kind is None:
        return None  # an empty or unknown feature: nothing to sample
    if kind in _POLYLINE_FIELD:
        other, runs = _message(buf, *body, _POLYLINE_FIELD[kind])
        sub = _scalar(other, _TYPE_FIELD[kind])
        rg_type = sub if kind == 3 else _LINE_TYPE_BASE[kind] + sub
    elif kind == 7:
        other, _ = _message(buf, *body, 1)  # StopSign.lane (1) is packed int64s
        positions = [v for w, v in other.get(2, []) if w == _LEN]
        if not positions:
            raise InputError("stop sign without a position", feature=f"map_features[{index}].stop_sign.position")
        (a, b) = positions[-1]
        rg_type, runs = RoadType.STOP_SIGN, [(a, 1, b - a)]
    else:
        _, runs = _message(buf, *body, 1)
        rg_type = _POLYGON_TYPES[kind]
    return feature_id, kind, int(rg_type), runs


def _roadgraph(buf: bytes, spans: list[tuple[int, int]], spacing: float) -> dict[str, np.ndarray]:
    found = [(i, f) for i, span in enumerate(spans) if (f := _map_feature(buf, span, i)) is not None]
    index = [i for i, f in found if f[3]]
    features = [f for _, f in found if f[3]]
    if not features:
        raise InputError("no map feature with points (offroad could never be flagged)", feature="map_features")
    counts = np.array([_count(f[3]) for f in features])
    points = _points(buf, *_expand([r for f in features for r in f[3]]))
    bad = np.flatnonzero(~_finite32(points).all(axis=1))
    if bad.size:  # before rings are sampled: an infinite edge would ask for infinitely many points
        feature = index[int(np.searchsorted(np.cumsum(counts), bad[0], side="right"))]
        raise InputError("non-finite coordinate", feature=f"map_features[{feature}]")
    bounds = np.concatenate([[0], np.cumsum(counts)])
    parts = [
        _ring(points[lo:hi], spacing, f"map_features[{i}]") if f[1] in _POLYGON_TYPES else points[lo:hi]
        for i, f, lo, hi in zip(index, features, bounds[:-1], bounds[1:], strict=True)
    ]
    counts = np.array([len(p) for p in parts])
    xyz64 = np.concatenate(parts)
    xyz = xyz64.astype(np.float32)
    # Consecutive features may share an id only by mistake; `dir` must still stop at each feature's end.
    run = np.repeat(np.arange(len(parts)), counts)
    return {
        "xyz": xyz, "dir": directions(xyz, run), "id": np.repeat(np.array([f[0] for f in features], np.int64), counts),
        "type": np.repeat(np.array([f[2] for f in features], np.int64), counts), "valid": np.ones(len(xyz), bool),
    }  # fmt: skip


# ---------------------------------------------------------------------------------- tracks


def _states(buf: bytes, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """ObjectState messages -> (N, 10) float64: x y z length width height heading vx vy valid."""
    out = np.zeros((len(starts), 10))
    _decode_fixed(buf, starts, lengths, _STATE_COLUMNS, out)
    out[:, 9] = out[:, 9] != 0
    return out


def _track(buf: bytes, span: tuple[int, int], index: int) -> tuple[int, int, Runs]:
    """(object id, object type, runs of its T states) of one Track."""
    other, runs = _message(buf, *span, 3)
    if _count(runs) != NUM_STEPS:
        raise InputError(f"expected {NUM_STEPS} states, got {_count(runs)}", feature=f"tracks[{index}].states")
    return _signed32(_scalar(other, 1)), _signed32(_scalar(other, 2)), runs


def _all_states(buf: bytes, tracks: list[tuple[int, int, Runs]]) -> np.ndarray:
    """(N, T, 10) states of every track; InputError at the first non-finite valid one."""
    states = _states(buf, *_expand([r for t in tracks for r in t[2]]))
    states = states.reshape(len(tracks), NUM_STEPS, 10)
    # Finite as float32 (what is stored): a double beyond float32's range is as bad as a NaN.
    bad = np.argwhere(~_finite32(states[..., :9]).all(axis=-1) & (states[..., 9] > 0))
    if bad.size:
        raise InputError(f"non-finite value at step {bad[0][1]}, which is valid", feature=f"tracks[{bad[0][0]}].states")
    return states


# -------------------------------------------------------------------------------- scenario


def _slot_order(
    positions: np.ndarray, valid_now: np.ndarray, sdc: int, predict: list[int], interest: np.ndarray, max_objects: int
) -> np.ndarray:
    """Track indices in WOMD's tf.Example slot order (module docstring), at most max_objects."""
    first = list(dict.fromkeys([*predict, sdc, *np.flatnonzero(interest).tolist()]))
    rest = np.setdiff1d(np.arange(len(positions)), first)
    dist = np.hypot(*(positions[rest] - positions[sdc]).T)
    dist = np.where(valid_now[rest], dist, np.inf)
    order = np.concatenate([np.asarray(first, dtype=np.int64), rest[np.argsort(dist, kind="stable")]])
    return order[:max_objects]


def _objects(buf: bytes, top: dict, max_objects: int) -> dict:
    tracks = [_track(buf, span, i) for i, span in enumerate(top.get("tracks", []))]
    if not tracks:
        raise InputError("no tracks", feature="tracks")
    num = len(tracks)
    sdc = _signed32(top["scalars"].get(6, -1))
    if not 0 <= sdc < num:
        raise InputError(f"sdc_track_index {sdc} is not one of the {num} tracks", feature="sdc_track_index")
    states = _all_states(buf, tracks)  # (N, T, 10)
    valid = states[..., 9] > 0
    if not valid[sdc, CURRENT_STEP]:
        raise InputError(f"the SDC (track {sdc}) is not valid at the current step", feature="sdc_track_index")
    object_ids = np.array([t[0] for t in tracks], dtype=np.int64)
    predict, difficulty = [], np.zeros(num, np.int64)
    for k, (track_index, level) in enumerate(top["predictions"]):
        if not 0 <= track_index < num:
            raise InputError(f"track_index {track_index} is not one of the {num} tracks",
                             feature=f"tracks_to_predict[{k}]")  # fmt: skip
        predict.append(track_index)
        difficulty[track_index] = level
    interest = np.isin(object_ids, top["interest"])
    order = _slot_order(states[:, CURRENT_STEP, :2], valid[:, CURRENT_STEP], sdc, predict, interest, max_objects)

    a = max_objects
    s, ok = states[order], valid[order]  # (n, T, 10), (n, T)
    n = len(order)

    def slots(values: np.ndarray, fill, dtype) -> np.ndarray:
        out = np.full((a,) + values.shape[1:], fill, dtype=dtype)
        out[:n] = values
        return out

    track_values = {
        "x": s[..., 0], "y": s[..., 1], "z": s[..., 2], "length": s[..., 3], "width": s[..., 4],
        "height": s[..., 5], "bbox_yaw": s[..., 6], "velocity_x": s[..., 7], "velocity_y": s[..., 8],
    }  # fmt: skip
    with np.errstate(over="ignore", invalid="ignore"):  # invalid steps may hold anything: they become -1
        tracks_out = {k: v.astype(np.float32) for k, v in track_values.items()}
    vx, vy = tracks_out["velocity_x"].astype(np.float64), tracks_out["velocity_y"].astype(np.float64)
    tracks_out["speed"] = np.hypot(vx, vy).astype(np.float32)
    tracks_out["vel_yaw"] = np.arctan2(vy, vx).astype(np.float32)
    stamps = np.rint(np.asarray(top["timestamps"]) * 1e6).astype(np.int64)  # (T,)
    return {
        "object_id": slots(object_ids[order].astype(np.float32), -1, np.float32),
        "object_type": slots(np.array([tracks[i][1] for i in order], np.float32), -1, np.float32),
        "is_sdc": slots((order == sdc).astype(np.int64), 0, np.int64),
        "tracks_to_predict": slots(np.isin(order, predict).astype(np.int64), 0, np.int64),
        "objects_of_interest": slots(interest[order].astype(np.int64), 0, np.int64),
        "difficulty_level": slots(difficulty[order], 0, np.int64),
        "tracks": {k: slots(np.where(ok, v, np.float32(-1)), -1, np.float32) for k, v in tracks_out.items()},
        "valid": slots(ok, False, bool),
        "timestamp_micros": slots(np.where(ok, stamps[None, :], -1), -1, np.int64),
        "sdc_xy": states[sdc, CURRENT_STEP, :2],
    }


def _traffic_lights(buf: bytes, spans: list[tuple[int, int]], max_lights: int) -> dict[str, np.ndarray]:
    """(T, L) arrays of WOMD's traffic_light_state features; all invalid when the record has none."""
    shape = (NUM_STEPS, max_lights)
    tl = {"state": np.full(shape, -1, np.int64), "valid": np.zeros(shape, np.int64), "id": np.full(shape, -1, np.int64)}
    if spans and len(spans) != NUM_STEPS:
        raise InputError(f"expected {NUM_STEPS} dynamic map states, got {len(spans)}", feature="dynamic_map_states")
    per_step = [_message(buf, *span, 1)[1] for span in spans]
    counts = np.array([_count(runs) for runs in per_step], dtype=np.int64)
    starts, lengths = _expand([r for runs in per_step for r in runs])
    step = np.repeat(np.arange(len(per_step)), counts)
    slot = np.arange(len(starts)) - np.repeat(np.cumsum(counts) - counts, counts)
    keep = slot < max_lights  # WOMD's tf.Examples have 16 slots: later lane states are dropped
    starts, lengths, step, slot = starts[keep], lengths[keep], step[keep], slot[keep]
    values = np.zeros((len(starts), 2), np.int64)  # lane, state
    stop_starts, stop_lengths = _decode_fixed(buf, starts, lengths, {1: (0, ""), 2: (1, "")}, values, nested=3)
    tl["id"][step, slot] = values[:, 0]
    tl["state"][step, slot] = values[:, 1]
    tl["valid"][step, slot] = 1
    xyz = np.full(shape + (3,), -1.0)  # (T, L, 3)
    has = stop_starts >= 0
    xyz[step, slot] = 0.0  # a light without a stop point is at (0, 0, 0), protobuf's default
    points = _points(buf, stop_starts[has], stop_lengths[has])
    xyz[step[has], slot[has]] = points
    bad = np.flatnonzero(~_finite32(points).all(axis=1))
    if bad.size:
        t, k = step[has][bad[0]], slot[has][bad[0]]
        raise InputError("non-finite stop point", feature=f"dynamic_map_states[{t}].lane_states[{k}]")
    for k, name in enumerate(("x", "y", "z")):
        tl[name] = xyz[..., k].astype(np.float32)
    return tl


def _top_level(buf: bytes) -> dict:
    top: dict = {"tracks": [], "maps": [], "dynamic": [], "predictions": [], "scalars": {}, "timestamps": []}
    interest: list[int] = []
    pos, end = 0, len(buf)
    while pos < end:
        field, wire, value, pos = _read_field(buf, pos, end)
        if field == 1 and wire == _I64:
            top["timestamps"].append(_fixed(buf, value, "<f8"))
        elif field == 1 and wire == _LEN:
            top["timestamps"].extend(np.frombuffer(buf[value[0] : value[1]], dtype="<f8").tolist())
        elif field == 2 and wire == _LEN:
            top["tracks"].append(value)
        elif field == 4:
            ids = decode_varints(memoryview(buf)[value[0] : value[1]]) if wire == _LEN else np.array([value])
            interest.extend(_signed32(int(v)) for v in ids)
        elif field == 5 and wire == _LEN:
            top["scenario_id"] = buf[value[0] : value[1]]
        elif field in (6, 10) and wire == _VARINT:
            top["scalars"][field] = value
        elif field == 7 and wire == _LEN:
            top["dynamic"].append(value)
        elif field == 8 and wire == _LEN:
            top["maps"].append(value)
        elif field == 11 and wire == _LEN:
            sub = {f: v for f, w, v in iter_fields(buf, *value) if w == _VARINT}
            top["predictions"].append((_signed32(sub.get(1, 0)), _signed32(sub.get(2, 0))))
    top["interest"] = np.asarray(interest, dtype=np.int64)
    return top


def decode_scenario_proto(
    buf: bytes,
    fallback_id: str,
    *,
    max_objects: int = MAX_OBJECTS,
    max_traffic_lights: int = MAX_TRAFFIC_LIGHTS,
    polygon_spacing: float = POLYGON_SPACING,
) -> WomdScenario:
    """Serialized Scenario -> WomdScenario with every roadgraph point (not yet fitted to a capacity)."""
    try:
        top = _top_level(buf)
        if len(top["timestamps"]) != NUM_STEPS:
            raise InputError(f"expected {NUM_STEPS} timestamps, got {len(top['timestamps'])}",
                             feature="timestamps_seconds")  # fmt: skip
        if not (np.isfinite(top["timestamps"]).all() and np.abs(top["timestamps"]).max() < 1e9):
            raise InputError("timestamps must be finite seconds", feature="timestamps_seconds")
        current = _signed32(top["scalars"].get(10, CURRENT_STEP))
        if current != CURRENT_STEP:
            raise InputError(f"expected {CURRENT_STEP}, got {current}", feature="current_time_index")
        obj = _objects(buf, top, max_objects)
        rg = _roadgraph(buf, top["maps"], polygon_spacing)
        tl = _traffic_lights(buf, top["dynamic"], max_traffic_lights)
    except ExampleDecodeError as exc:
        raise InputError(f"record is not a well-formed Scenario proto ({exc})") from None
    scenario_id = fallback_id
    if "scenario_id" in top:
        try:
            scenario_id = top["scenario_id"].decode("utf-8")
        except UnicodeDecodeError:
            raise InputError("scenario id is not UTF-8", feature="scenario_id") from None
    stamps = np.rint(np.asarray(top["timestamps"]) * 1e6).astype(np.int64)
    scenario = WomdScenario(
        scenario_id=scenario_id, object_id=obj["object_id"], object_type=obj["object_type"],
        is_sdc=obj["is_sdc"], tracks_to_predict=obj["tracks_to_predict"],
        objects_of_interest=obj["objects_of_interest"], difficulty_level=obj["difficulty_level"],
        tracks=obj["tracks"], valid=obj["valid"], timestamp_micros=obj["timestamp_micros"],
        rg_xyz=rg["xyz"], rg_dir=rg["dir"], rg_id=rg["id"], rg_type=rg["type"], rg_valid=rg["valid"],
        tl=tl, tl_timestamp_micros=stamps,
    )  # fmt: skip
    # Every check a tf.Example gets holds by construction or was made above (finite float32 values
    # where valid, one SDC valid now, 0/1 flags, shapes); tests/test_scenario_proto.py re-checks
    # the converted sample with parse_features.
    return scenario
