"""WOMD tf.Example features -> a validated `WomdScenario` of numpy arrays (SPEC §1).

The feature schema is declared once here (names, kinds, per-object/per-step layout); the
Parquet store schema and the writer of synthetic records derive from it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.util.input_error import InputError
from pipeline.womd.example_proto import ExampleDecodeError, Feature, decode_example, encode_example
from sim.scenario import CURRENT_STEP, NUM_FUTURE, NUM_PAST

NUM_CURRENT = 1
PERIODS = {"past": NUM_PAST, "current": NUM_CURRENT, "future": NUM_FUTURE}

# Per-object, per-step float32 track fields, in the store's column order.
TRACK_FLOAT_FIELDS = (
    "x", "y", "z", "bbox_yaw", "vel_yaw", "speed", "velocity_x", "velocity_y", "length", "width", "height",
)  # fmt: skip
ROADGRAPH_VEC_FIELDS = ("xyz", "dir")  # float32 [R, 3]
TL_INT_FIELDS = ("state", "valid", "id")  # int64 [T, L]
TL_FLOAT_FIELDS = ("x", "y", "z")  # float32 [T, L]
PATH_FIELDS = {"xyz": "float", "valid": "int64", "id": "int64", "arc_length": "float", "on_route": "int64"}


@dataclass
class WomdScenario:
    """One scenario. A objects, T = 91 steps, R roadgraph points, L traffic-light slots.

    Values are the record's own (float32 bit-exact); arrays are (A, T) etc. as noted.
    """

    scenario_id: str
    object_id: np.ndarray  # (A,) float32
    object_type: np.ndarray  # (A,) float32
    is_sdc: np.ndarray  # (A,) int64
    tracks_to_predict: np.ndarray  # (A,) int64
    objects_of_interest: np.ndarray  # (A,) int64
    difficulty_level: np.ndarray | None  # (A,) int64, optional
    tracks: dict[str, np.ndarray]  # name -> (A, T) float32 for TRACK_FLOAT_FIELDS
    valid: np.ndarray  # (A, T) bool
    timestamp_micros: np.ndarray  # (A, T) int64
    rg_xyz: np.ndarray  # (R, 3) float32
    rg_dir: np.ndarray  # (R, 3) float32
    rg_id: np.ndarray  # (R,) int64
    rg_type: np.ndarray  # (R,) int64
    rg_valid: np.ndarray  # (R,) bool
    tl: dict[str, np.ndarray] | None  # state/valid/id int64, x/y/z float32: (T, L); None if absent
    tl_timestamp_micros: np.ndarray | None  # (T,) int64
    paths: dict[str, np.ndarray] = field(default_factory=dict)  # optional path_samples/*, flat

    @property
    def num_objects(self) -> int:
        return int(self.object_id.shape[0])

    @property
    def sdc_index(self) -> int:
        return int(np.flatnonzero(self.is_sdc == 1)[0])


def _get(features: dict[str, Feature], name: str, kind: str, length: int | None, what: str) -> np.ndarray:
    if name not in features:
        raise InputError("missing required feature", feature=name)
    feat = features[name]
    if feat.kind != kind:
        raise InputError(f"expected a {kind}_list, got a {feat.kind}_list", feature=name)
    value = np.asarray(feat.value)
    if length is not None and value.shape[0] != length:
        raise InputError(f"expected {length} values ({what}), got {value.shape[0]}", feature=name)
    return value


def _check_binary(values: np.ndarray, name: str) -> np.ndarray:
    bad = np.flatnonzero((values != 0) & (values != 1))
    if bad.size:
        raise InputError(f"values must be 0 or 1, found {values.flat[bad[0]]} at index {bad[0]}", feature=name)
    return values.astype(bool)


def _check_finite_where_valid(values: np.ndarray, valid: np.ndarray, name: str, unit: str) -> None:
    """values (..., K) or same shape as valid; valid broadcastable on leading dims."""
    finite = np.isfinite(values)
    if finite.ndim > valid.ndim:
        finite = finite.all(axis=-1)
    bad = np.argwhere(~finite & valid)
    if bad.size:
        where = ", ".join(f"{u} {i}" for u, i in zip(unit.split(","), bad[0], strict=True))
        raise InputError(f"non-finite value at {where}, which is valid", feature=name)


def parse_features(features: dict[str, Feature], fallback_id: str) -> WomdScenario:
    """Validate decoded features and assemble a WomdScenario. Raises InputError naming the feature."""
    object_id = _get(features, "state/id", "float", None, "objects")
    num_objects = int(object_id.shape[0])
    if num_objects == 0:
        raise InputError("no object slots", feature="state/id")
    per_obj = f"{num_objects} objects"

    def obj(name: str, kind: str) -> np.ndarray:
        return _get(features, f"state/{name}", kind, num_objects, per_obj)

    object_type = obj("type", "float")
    is_sdc = obj("is_sdc", "int64")
    _check_binary(is_sdc, "state/is_sdc")
    sdc = np.flatnonzero(is_sdc == 1)
    if sdc.size != 1:
        raise InputError(f"expected exactly one SDC, found {sdc.size}", feature="state/is_sdc")
    ttp = obj("tracks_to_predict", "int64")
    ooi = obj("objects_of_interest", "int64")
    difficulty = obj("difficulty_level", "int64") if "state/difficulty_level" in features else None

    def track(name: str, kind: str) -> np.ndarray:
        parts = []
        for period, steps in PERIODS.items():
            key = f"state/{period}/{name}"
            parts.append(
                _get(features, key, kind, num_objects * steps, f"{num_objects} objects x {steps} steps").reshape(
                    num_objects, steps
                )
            )
        return np.concatenate(parts, axis=1)  # (A, T)

    valid_raw = track("valid", "int64")
    for period in PERIODS:
        _check_binary(features[f"state/{period}/valid"].value, f"state/{period}/valid")
    valid = valid_raw.astype(bool)
    if not valid[sdc[0], CURRENT_STEP]:
        raise InputError(f"the SDC (object {sdc[0]}) is not valid at the current step", feature="state/current/valid")
    tracks: dict[str, np.ndarray] = {}
    for name in TRACK_FLOAT_FIELDS:
        values = track(name, "float")
        for period, (lo, hi) in _period_slices().items():
            _check_finite_where_valid(values[:, lo:hi], valid[:, lo:hi], f"state/{period}/{name}", "object,step")
        tracks[name] = values
    timestamps = track("timestamp_micros", "int64")

    num_points = int(_get(features, "roadgraph_samples/id", "int64", None, "points").shape[0])
    rg_id = _get(features, "roadgraph_samples/id", "int64", num_points, "points")
    rg_type = _get(features, "roadgraph_samples/type", "int64", num_points, f"{num_points} points")
    rg_valid = _check_binary(
        _get(features, "roadgraph_samples/valid", "int64", num_points, f"{num_points} points"),
        "roadgraph_samples/valid",
    )
    if not rg_valid.any():
        raise InputError("no valid roadgraph point (offroad could never be flagged)", feature="roadgraph_samples/valid")
    rg_vec = {}
    for name in ROADGRAPH_VEC_FIELDS:
        key = f"roadgraph_samples/{name}"
        rg_vec[name] = _get(features, key, "float", 3 * num_points, f"{num_points} points x 3").reshape(num_points, 3)
        _check_finite_where_valid(rg_vec[name], rg_valid, key, "point")

    tl, tl_ts = _parse_traffic_lights(features)
    paths = {
        name: _get(features, f"path_samples/{name}", kind, None, "")
        for name, kind in PATH_FIELDS.items()
        if f"path_samples/{name}" in features
    }
    scenario_id = fallback_id
    if "scenario/id" in features:
        ids = features["scenario/id"]
        if ids.kind != "bytes" or len(ids.value) != 1:
            raise InputError("expected one bytes value", feature="scenario/id")
        try:
            scenario_id = ids.value[0].decode("utf-8")
        except UnicodeDecodeError:
            raise InputError("scenario id is not UTF-8", feature="scenario/id") from None
    return WomdScenario(
        scenario_id=scenario_id,
        object_id=object_id, object_type=object_type, is_sdc=is_sdc, tracks_to_predict=ttp,
        objects_of_interest=ooi, difficulty_level=difficulty, tracks=tracks, valid=valid,
        timestamp_micros=timestamps, rg_xyz=rg_vec["xyz"], rg_dir=rg_vec["dir"], rg_id=rg_id,
        rg_type=rg_type, rg_valid=rg_valid, tl=tl, tl_timestamp_micros=tl_ts, paths=paths,
    )  # fmt: skip


def _period_slices() -> dict[str, tuple[int, int]]:
    out, lo = {}, 0
    for period, steps in PERIODS.items():
        out[period] = (lo, lo + steps)
        lo += steps
    return out


def _parse_traffic_lights(features: dict[str, Feature]) -> tuple[dict[str, np.ndarray] | None, np.ndarray | None]:
    keys = [f"traffic_light_state/{p}/{n}" for p in PERIODS for n in TL_INT_FIELDS + TL_FLOAT_FIELDS]
    present = [k for k in keys if k in features]
    if not present:
        return None, None
    if len(present) != len(keys):
        missing = next(k for k in keys if k not in features)
        raise InputError("missing required feature (other traffic-light features are present)", feature=missing)
    num_lights = len(features["traffic_light_state/current/state"])
    tl: dict[str, np.ndarray] = {}
    for name in TL_INT_FIELDS + TL_FLOAT_FIELDS:
        kind = "int64" if name in TL_INT_FIELDS else "float"
        tl[name] = np.concatenate([
            _get(features, f"traffic_light_state/{p}/{name}", kind, steps * num_lights,
                 f"{steps} steps x {num_lights} lights").reshape(steps, num_lights)
            for p, steps in PERIODS.items()
        ])  # fmt: skip
    valid = tl["valid"]
    for p, (lo, hi) in _period_slices().items():
        _check_binary(valid[lo:hi], f"traffic_light_state/{p}/valid")
        for name in TL_FLOAT_FIELDS:
            _check_finite_where_valid(
                tl[name][lo:hi], valid[lo:hi].astype(bool), f"traffic_light_state/{p}/{name}", "step,light"
            )
    ts_keys = [f"traffic_light_state/{p}/timestamp_micros" for p in PERIODS]
    ts = None
    if all(k in features for k in ts_keys):
        ts = np.concatenate(
            [_get(features, k, "int64", s, f"{s} steps") for k, s in zip(ts_keys, PERIODS.values(), strict=True)]
        )
    return tl, ts


def decode_scenario(data: bytes, fallback_id: str) -> WomdScenario:
    """Serialized tf.Example -> WomdScenario. InputError (with feature name) on bad content."""
    try:
        features = decode_example(data)
    except ExampleDecodeError as exc:
        raise InputError(f"record is not a tf.train.Example ({exc})") from None
    return parse_features(features, fallback_id)


def fallback_scenario_id(path: str | Path, record_index: int) -> str:
    """The id of a record without `scenario/id`: `<file stem>:<record index>`."""
    return f"{Path(path).name.split('.')[0]}:{record_index}"


def scenario_to_features(s: WomdScenario) -> dict[str, np.ndarray | list[bytes]]:
    """The inverse of parse_features: WomdScenario -> {feature name: values} for the writer."""
    out: dict[str, np.ndarray | list[bytes]] = {"scenario/id": [s.scenario_id.encode("utf-8")]}
    out["state/id"], out["state/type"] = s.object_id.astype(np.float32), s.object_type.astype(np.float32)
    out["state/is_sdc"], out["state/tracks_to_predict"] = s.is_sdc, s.tracks_to_predict
    out["state/objects_of_interest"] = s.objects_of_interest
    if s.difficulty_level is not None:
        out["state/difficulty_level"] = s.difficulty_level
    for period, (lo, hi) in _period_slices().items():
        for name in TRACK_FLOAT_FIELDS:
            out[f"state/{period}/{name}"] = s.tracks[name][:, lo:hi].astype(np.float32).ravel()
        out[f"state/{period}/valid"] = s.valid[:, lo:hi].astype(np.int64).ravel()
        out[f"state/{period}/timestamp_micros"] = s.timestamp_micros[:, lo:hi].astype(np.int64).ravel()
        if s.tl is not None:
            for name in TL_INT_FIELDS:
                out[f"traffic_light_state/{period}/{name}"] = s.tl[name][lo:hi].astype(np.int64).ravel()
            for name in TL_FLOAT_FIELDS:
                out[f"traffic_light_state/{period}/{name}"] = s.tl[name][lo:hi].astype(np.float32).ravel()
            if s.tl_timestamp_micros is not None:
                out[f"traffic_light_state/{period}/timestamp_micros"] = s.tl_timestamp_micros[lo:hi].astype(np.int64)
    out["roadgraph_samples/xyz"] = s.rg_xyz.astype(np.float32).ravel()
    out["roadgraph_samples/dir"] = s.rg_dir.astype(np.float32).ravel()
    out["roadgraph_samples/id"] = s.rg_id.astype(np.int64)
    out["roadgraph_samples/type"] = s.rg_type.astype(np.int64)
    out["roadgraph_samples/valid"] = s.rg_valid.astype(np.int64)
    for name, values in s.paths.items():
        out[f"path_samples/{name}"] = values
    return out


def encode_scenario(s: WomdScenario) -> bytes:
    """WomdScenario -> serialized tf.Example (what `TFRecordWriter.write` takes)."""
    return encode_example(scenario_to_features(s))
