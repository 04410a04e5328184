"""Progress along the logged route: replaying the log, loops, invalid steps, a loop reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.womd.features import decode_scenario
from pipeline.womd.tfrecord import iter_records
from sim.route_progress import SEARCH_AHEAD, SEARCH_BEHIND, build_route, progress_ratio, project
from sim.scenario import CURRENT_STEP


def _replay(xy: torch.Tensor, valid: torch.Tensor):
    """Arc length and PR of the logged positions themselves, t = 10..90."""
    route = build_route(xy, valid)
    s_prev = route.time_arc[:, CURRENT_STEP]
    s0 = project(route, xy[:, CURRENT_STEP], s_prev)
    arcs, prs = [], []
    s = s0
    for t in range(CURRENT_STEP, xy.shape[1]):
        s = project(route, xy[:, t], s)
        arcs.append(s)
        prs.append(progress_ratio(route, xy[:, t], s, s0))
    return route, torch.stack(arcs, 1), torch.stack(prs, 1)


def test_straight_route_goes_from_zero_to_one_monotonically():
    t = torch.arange(91, dtype=torch.float64)
    xy = torch.stack([t * 1.5, 0.1 * t], dim=-1)[None]
    route, arcs, pr = _replay(xy, torch.ones(1, 91, dtype=torch.bool))
    np.testing.assert_allclose(arcs[0].numpy(), route.time_arc[0, CURRENT_STEP:].numpy(), atol=1e-9)
    assert pr[0, 0] == 0 and pr[0, -1] == 1
    assert (pr[0, 1:] >= pr[0, :-1]).all()


def test_self_overlapping_loop_keeps_progress_monotone():
    # One and a half laps of a circle of radius 10 m: the second lap lies on the first.
    theta = torch.linspace(0, 3 * math.pi, 91, dtype=torch.float64)
    xy = torch.stack([10 * torch.cos(theta), 10 * torch.sin(theta)], dim=-1)[None]
    valid = torch.ones(1, 91, dtype=torch.bool)
    route, arcs, _ = _replay(xy, valid)
    np.testing.assert_allclose(arcs[0].numpy(), route.time_arc[0, CURRENT_STEP:].numpy(), atol=1e-6)
    # Without the arc window, the nearest route point of a position on the second lap is on the
    # first lap (a full lap, 2*pi*10 m, less): that is the jump the window prevents.
    pts = xy[0].numpy()
    q = pts[80]
    global_s = _loop_project(pts, 91, q, s_prev=float("nan"))  # NaN window: no segment qualifies
    assert arcs[0, 80 - CURRENT_STEP] - global_s == pytest.approx(2 * math.pi * 10, rel=0.02)


def _loop_project(points: np.ndarray, n: int, q: np.ndarray, s_prev: float) -> float:
    """Reference: plain loop over the route's n-1 segments with the same arc window."""
    best, best_s, start = math.inf, 0.0, 0.0
    candidates = []
    for k in range(n - 1):
        a, b = points[k], points[k + 1]
        length = float(np.linalg.norm(b - a))
        u = 0.0 if length == 0 else min(1.0, max(0.0, float(np.dot(q - a, b - a)) / length**2))
        dist = float(np.linalg.norm(a + u * (b - a) - q))
        candidates.append((start, start + length, dist, start + u * length))
        start += length
    window = [c for c in candidates if c[1] >= s_prev - SEARCH_BEHIND and c[0] <= s_prev + SEARCH_AHEAD]
    for _, _, dist, s in window or candidates:
        if dist < best:
            best, best_s = dist, s
    return best_s


def test_projection_matches_loop_reference_with_invalid_steps():
    rng = np.random.default_rng(4)
    b, t = 6, 91
    steps = rng.normal(0, 1, (b, t, 2)).cumsum(1) + np.arange(t)[None, :, None] * np.array([1.0, 0.3])
    valid = rng.random((b, t)) > 0.15
    valid[:, CURRENT_STEP] = True
    xy = torch.tensor(steps)
    route = build_route(xy, torch.tensor(valid))
    q = torch.tensor(steps[:, CURRENT_STEP + 5] + rng.normal(0, 1.0, (b, 2)))
    s_prev = route.time_arc[:, CURRENT_STEP] + torch.tensor(rng.uniform(0, 3, b))
    got = project(route, q, s_prev)
    for i in range(b):
        pts = steps[i][valid[i]]
        assert float(got[i]) == pytest.approx(_loop_project(pts, len(pts), q[i].numpy(), float(s_prev[i])), abs=1e-6)
        # time_arc: cumulative length along valid points, by a loop.
        arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        np.testing.assert_allclose(route.time_arc[i][torch.tensor(valid[i])].numpy(), arc, atol=1e-9)


def test_real_womd_sdc_log_replay(womd_sample):
    ((_, data),) = list(iter_records(womd_sample))
    s = decode_scenario(data, "x")
    i = s.sdc_index
    xy = torch.tensor(np.stack([s.tracks["x"][i], s.tracks["y"][i]], -1), dtype=torch.float64)[None]
    _, _, pr = _replay(xy, torch.tensor(s.valid[i])[None])
    assert pr[0, 0] == 0 and pr[0, -1] == 1 and (pr[0, 1:] >= pr[0, :-1] - 1e-9).all()
