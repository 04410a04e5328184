"""Hand-built scenarios for simulator tests: straight lanes, chosen objects, explicit road edges."""

from __future__ import annotations

import numpy as np
import torch

from sim.scenario import NUM_STEPS, ObjectMeta, RectSegments, RoadGraph, Scenario, TrafficLights, Trajectory

T = NUM_STEPS


def constant_speed_track(x0: float, y0: float, yaw: float, speed: float, steps: int = T) -> np.ndarray:
    """(T, 5) x, y, yaw, vx, vy moving straight at constant speed."""
    t = np.arange(steps) * 0.1
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack(
        [
            x0 + c * speed * t,
            y0 + s * speed * t,
            np.full(steps, yaw),
            np.full(steps, c * speed),
            np.full(steps, s * speed),
        ],
        -1,
    )


def edge_line(x0: float, x1: float, y: float, left_is_drivable_up: bool, spacing: float = 0.5):
    """Road-edge points (N, 3) and dirs along y = const; drivable area on the left of travel."""
    n = round(abs(x1 - x0) / spacing) + 1
    xs = np.linspace(x0, x1, n) if left_is_drivable_up else np.linspace(x1, x0, n)
    pts = np.stack([xs, np.full(n, y), np.zeros(n)], -1)
    d = np.zeros_like(pts)
    d[:-1] = pts[1:] - pts[:-1]
    d[:-1] /= np.linalg.norm(d[:-1], axis=1, keepdims=True)
    return pts, d


def make_scenario(
    tracks: list[np.ndarray],
    dims: list[tuple[float, float]],
    sdc: int = 0,
    valid: list[np.ndarray] | None = None,
    edges: list[tuple[np.ndarray, np.ndarray]] = (),
    scenario_id: str = "hand",
) -> Scenario:
    """One scenario (B = 1) from per-object tracks (T, 5) and (length, width), road-edge polylines."""
    a = len(tracks)
    arr = np.stack(tracks).astype(np.float32)  # (A, T, 5)
    ok = np.ones((a, T), bool) if valid is None else np.stack(valid)
    arr = np.where(ok[..., None], arr, 0.0)
    xyz = np.concatenate([arr[..., :2], np.zeros((a, T, 1), np.float32)], -1)
    lw = np.array([[length, width, 1.5] for length, width in dims], np.float32)
    log = Trajectory(
        xyz=torch.tensor(xyz)[None], yaw=torch.tensor(arr[..., 2])[None], vel=torch.tensor(arr[..., 3:5])[None],
        dims=torch.tensor(lw)[None], valid=torch.tensor(ok)[None],
    )  # fmt: skip
    is_sdc = np.zeros(a, bool)
    is_sdc[sdc] = True
    objects = ObjectMeta(
        object_id=torch.arange(a)[None], object_type=torch.ones(1, a, dtype=torch.long),
        is_sdc=torch.tensor(is_sdc)[None], tracks_to_predict=torch.zeros(1, a, dtype=torch.bool),
        objects_of_interest=torch.zeros(1, a, dtype=torch.bool), slot_valid=torch.tensor(ok.any(1))[None],
        sdc_index=torch.tensor([sdc]),
    )  # fmt: skip
    pts = [p for p, _ in edges] or [np.zeros((1, 3))]
    dirs = [d for _, d in edges] or [np.zeros((1, 3))]
    ids = [np.full(len(p), k) for k, p in enumerate(pts)]
    rg_valid = np.ones(sum(len(p) for p in pts), bool) if edges else np.zeros(1, bool)
    roadgraph = RoadGraph(
        xyz=torch.tensor(np.concatenate(pts), dtype=torch.float32)[None],
        dir=torch.tensor(np.concatenate(dirs), dtype=torch.float32)[None],
        type=torch.full((1, len(rg_valid)), 15, dtype=torch.long), id=torch.tensor(np.concatenate(ids))[None],
        valid=torch.tensor(rg_valid)[None],
    )  # fmt: skip
    lights = TrafficLights(
        state=torch.zeros(1, T, 0, dtype=torch.long), xyz=torch.zeros(1, T, 0, 3),
        id=torch.zeros(1, T, 0, dtype=torch.long), valid=torch.zeros(1, T, 0, dtype=torch.bool),
    )  # fmt: skip
    empty = RectSegments(
        rect=torch.zeros(1, 1, 5), index=torch.zeros(1, 1, dtype=torch.long), valid=torch.zeros(1, 1, dtype=torch.bool)
    )
    return Scenario((scenario_id,), log, objects, roadgraph, lights, empty, empty)


class FixedActionPlanner:
    """A planner (sim/planners.py interface) that takes the same action at every step."""

    def __init__(self, action: tuple[float, ...], dynamics: str = "bicycle", name: str = "fixed") -> None:
        self.action, self.dynamics, self.name = action, dynamics, name

    def act(self, sim, state):
        return torch.tensor([self.action], dtype=state.yaw.dtype, device=state.yaw.device).expand(sim.batch, -1)
