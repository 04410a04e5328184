"""Fit a scenario's roadgraph to a fixed number of points: WOMD's 20,000 (v1.0-v1.1) or 30,000 (v1.2+).

A store holds one capacity (recorded in its manifest), so every scenario of a store has the same
R, as in WOMD's own tf.Examples. Too many points: the `capacity` valid points nearest the SDC at
the current step are kept, in their original order (their `dir` still points to the next point
of the full polyline). Too few: padded with invalid points that hold -1 everywhere.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pipeline.util.input_error import InputError
from pipeline.womd.features import WomdScenario
from sim.scenario import CURRENT_STEP

WOMD_CAPACITIES = {20_000: "v1.0-v1.1", 30_000: "v1.2+"}
SCENARIO_DEFAULT_CAPACITY = 30_000  # Scenario protos carry every point: fit them as v1.2+ tf.Examples do


def check_capacity(points: int | None) -> None:
    if points is not None and points < 1:
        raise InputError(f"--roadgraph-points must be positive, got {points}")


def fit_roadgraph(s: WomdScenario, capacity: int) -> WomdScenario:
    """The scenario with exactly `capacity` roadgraph points (module docstring)."""
    r = int(s.rg_id.shape[0])
    if r == capacity:
        return s
    keep = np.flatnonzero(s.rg_valid)
    if keep.size > capacity:
        sdc = s.sdc_index
        centre = np.array([s.tracks["x"][sdc, CURRENT_STEP], s.tracks["y"][sdc, CURRENT_STEP]], np.float64)
        dist = np.hypot(*(s.rg_xyz[keep, :2].astype(np.float64) - centre).T)
        keep = np.sort(keep[np.argsort(dist, kind="stable")[:capacity]])
    n = keep.size

    def pad(values: np.ndarray, fill) -> np.ndarray:
        out = np.full((capacity,) + values.shape[1:], fill, dtype=values.dtype)
        out[:n] = values[keep]
        return out

    return dataclasses.replace(
        s, rg_xyz=pad(s.rg_xyz, -1), rg_dir=pad(s.rg_dir, -1), rg_id=pad(s.rg_id, -1),
        rg_type=pad(s.rg_type, -1), rg_valid=pad(s.rg_valid, False),
    )  # fmt: skip
