"""Procedural WOMD-format scenarios in milliseconds: a curved multi-lane road with vehicles in
their lanes (SUMO, which makes the real data, needs seconds per network). The test fixtures
(tests/procedural.py) and the quickstart's calibration (pipeline/workflows/calibrate.py) both
use them, each with its own `RoadShape`.

Every scenario is a `WomdScenario` in the SPEC §1 schema. Its lanes (type 2), lane markings (6)
and two road edges (15, the drivable area on their left) follow a circular arc of random
curvature. The vehicles fill the lanes 16 m apart (plus jitter) and share one speed profile with
a small acceleration, so gaps stay constant and boxes never overlap.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.womd.features import TL_FLOAT_FIELDS, TL_INT_FIELDS, TRACK_FLOAT_FIELDS, WomdScenario, encode_scenario
from pipeline.womd.tfrecord import Compression, TFRecordWriter
from sim.scenario import DT, NUM_STEPS

LANE_WIDTH = 3.6  # m
POINT_SPACING = 0.5  # m between roadgraph samples
NUM_SLOTS = 128
NUM_LIGHT_SLOTS = 16


@dataclass(frozen=True)
class RoadShape:
    """What a scenario's seed draws from: lanes in [lanes_low, lanes_high), curvature in
    ±max_curvature [1/m], vehicles in [objects_low, objects_high); car_share of them 4.5 x 2 m
    cars, the others 8 x 2.5 m trucks (None: all cars, and no draw for it)."""

    lanes_low: int = 2
    lanes_high: int = 4
    max_curvature: float = 1 / 150
    road_length: float = 300.0  # m of centre line
    objects_low: int = 4
    objects_high: int = 12
    car_share: float | None = 0.85


def _arc(s: np.ndarray, offset: float, curvature: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points at arc length s along a lane offset laterally (left +) from a circular centre line."""
    heading = curvature * s
    if abs(curvature) < 1e-9:
        cx, cy = s, np.zeros_like(s)
    else:
        cx, cy = np.sin(heading) / curvature, (1 - np.cos(heading)) / curvature
    return cx - offset * np.sin(heading), cy + offset * np.cos(heading), heading


def _polyline(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xyz = np.stack([x, y, np.zeros_like(x)], axis=-1)
    d = np.diff(xyz, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
    return xyz, np.concatenate([d, np.zeros((1, 3))])  # last point: dir (0, 0, 0), as in WOMD


def make_scenario(seed: int, scenario_id: str, shape: RoadShape = RoadShape()) -> WomdScenario:
    """One deterministic scenario from `seed`."""
    rng = np.random.default_rng(seed)
    num_lanes = int(rng.integers(shape.lanes_low, shape.lanes_high))
    curvature = float(rng.uniform(-shape.max_curvature, shape.max_curvature))
    s_road = np.arange(0.0, shape.road_length + 1e-6, POINT_SPACING)
    half = num_lanes * LANE_WIDTH / 2
    lines = [(-half + (k + 0.5) * LANE_WIDTH, 2, False) for k in range(num_lanes)]  # (offset, type, reversed)
    lines += [(-half + k * LANE_WIDTH, 6, False) for k in range(1, num_lanes)]
    lines += [(-half, 15, False), (half, 15, True)]  # right edge forward, left edge backward
    xyz, dirs, ids, types = [], [], [], []
    for polyline_id, (offset, kind, reverse) in enumerate(lines):
        x, y, _ = _arc(s_road[::-1] if reverse else s_road, offset, curvature)
        p, d = _polyline(x, y)
        xyz.append(p), dirs.append(d), ids.append(np.full(len(p), polyline_id)), types.append(np.full(len(p), kind))
    rg_xyz = np.concatenate(xyz).astype(np.float32)

    num_objects = int(rng.integers(shape.objects_low, shape.objects_high))
    tracks = {n: np.full((NUM_SLOTS, NUM_STEPS), -1.0, np.float32) for n in TRACK_FLOAT_FIELDS}
    valid = np.zeros((NUM_SLOTS, NUM_STEPS), bool)
    lane_of = np.arange(num_objects) % num_lanes
    s0 = 20.0 + 16.0 * (np.arange(num_objects) // num_lanes) + rng.uniform(0, 3, num_objects)
    speed = np.maximum(rng.uniform(5.0, 12.0) + rng.uniform(-0.3, 0.3) * np.arange(NUM_STEPS) * DT, 0.5)  # (T,)
    travelled = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * DT)])  # (T,) m
    for i in range(num_objects):
        x, y, heading = _arc(s0[i] + travelled, -half + (lane_of[i] + 0.5) * LANE_WIDTH, curvature)
        car = shape.car_share is None or rng.random() < shape.car_share
        length, width = (4.5, 2.0) if car else (8.0, 2.5)
        tracks["x"][i], tracks["y"][i], tracks["z"][i] = x, y, 0.0
        tracks["bbox_yaw"][i] = tracks["vel_yaw"][i] = heading
        tracks["velocity_x"][i], tracks["velocity_y"][i] = speed * np.cos(heading), speed * np.sin(heading)
        tracks["speed"][i] = speed
        tracks["length"][i], tracks["width"][i], tracks["height"][i] = length, width, 1.6
        valid[i] = True
    sdc = int(rng.integers(0, num_objects))
    object_id = np.full(NUM_SLOTS, -1.0, np.float32)
    object_id[:num_objects] = np.arange(num_objects) + 100
    object_type = np.full(NUM_SLOTS, -1.0, np.float32)
    object_type[:num_objects] = 1.0
    is_sdc = np.zeros(NUM_SLOTS, np.int64)
    is_sdc[sdc] = 1
    timestamps = np.where(valid, (np.arange(NUM_STEPS) * 100_000)[None], -1).astype(np.int64)
    tl = {n: np.full((NUM_STEPS, NUM_LIGHT_SLOTS), -1, np.int64) for n in TL_INT_FIELDS}
    tl.update({n: np.full((NUM_STEPS, NUM_LIGHT_SLOTS), -1.0, np.float32) for n in TL_FLOAT_FIELDS})
    tl["valid"][:] = 0
    return WomdScenario(
        scenario_id=scenario_id, object_id=object_id, object_type=object_type, is_sdc=is_sdc,
        tracks_to_predict=is_sdc.copy(), objects_of_interest=np.zeros(NUM_SLOTS, np.int64), difficulty_level=None,
        tracks=tracks, valid=valid, timestamp_micros=timestamps, rg_xyz=rg_xyz,
        rg_dir=np.concatenate(dirs).astype(np.float32), rg_id=np.concatenate(ids).astype(np.int64),
        rg_type=np.concatenate(types).astype(np.int64), rg_valid=np.ones(len(rg_xyz), bool), tl=tl,
        tl_timestamp_micros=(np.arange(NUM_STEPS) * 100_000).astype(np.int64),
    )  # fmt: skip


def write_scenarios(
    path: Path, count: int, seed: int, prefix: str, compression: Compression = Compression.NONE,
    shape: RoadShape = RoadShape(),
) -> Path:  # fmt: skip
    """Write `count` procedural scenarios (ids `<prefix>-<k>`) to one TFRecord file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with TFRecordWriter(path, compression) as w:
        for k in range(count):
            w.write(encode_scenario(make_scenario(seed * 100_003 + k, f"{prefix}-{k:05d}", shape)))
    return path
