"""Kinematic infeasibility, log divergence and wrong-way against hand-computed cases and a loop."""

from __future__ import annotations

import math

import numpy as np
import torch

from sim.dynamics import KinematicState
from sim.metrics import kinematic_infeasibility, log_divergence, wrong_way


def _state(x, y, yaw, v):
    t = lambda a: torch.tensor(a, dtype=torch.float64)  # noqa: E731
    yaw = t(yaw)
    return KinematicState(t(x), t(y), yaw, t(v) * torch.cos(yaw), t(v) * torch.sin(yaw))


def test_kinematic_infeasibility_thresholds():
    prev = _state([0.0, 0.0, 0.0, 0.0], [0.0] * 4, [0.0] * 4, [10.0, 10.0, 10.0, 10.0])
    # Speeds after 0.1 s: +1.0 m/s (a = 10, feasible), +1.1 (a = 11 > 10.4), same speed but turned
    # by 0.2 rad over ~1 m (κ = 0.2, feasible) and by 0.4 rad (κ = 0.4 > 0.3).
    cur = _state([1.0, 1.0, 1.0, 1.0], [0.0] * 4, [0.0, 0.0, 0.2, 0.4], [11.0, 11.1, 10.0, 10.0])
    valid = torch.ones(4, dtype=torch.bool)
    assert kinematic_infeasibility(prev, cur, valid, valid).tolist() == [False, True, False, True]
    invalid = torch.tensor([True, False, True, False])
    assert kinematic_infeasibility(prev, cur, valid, invalid).tolist() == [False, False, False, False]


def test_log_divergence_is_euclidean():
    assert log_divergence(torch.tensor([[3.0, 4.0]]), torch.zeros(1, 2)).tolist() == [5.0]


def test_wrong_way_against_a_loop():
    rng = np.random.default_rng(2)
    b, t = 50, 91
    log_xy = rng.normal(0, 1, (b, t, 2)).cumsum(1)
    log_yaw = rng.uniform(-math.pi, math.pi, (b, t))
    valid = rng.random((b, t)) > 0.2
    xy = log_xy[:, 40] + rng.normal(0, 2.5, (b, 2))
    yaw = log_yaw[:, 40] + rng.normal(0, 1.0, b)
    got = wrong_way(*(torch.tensor(a) for a in (xy, yaw, log_xy, log_yaw)), torch.tensor(valid))
    for i in range(b):
        d = [math.dist(xy[i], log_xy[i, k]) if valid[i, k] else math.inf for k in range(t)]
        k = int(np.argmin(d))
        diff = abs((yaw[i] - log_yaw[i, k] + math.pi) % (2 * math.pi) - math.pi)
        assert bool(got[i]) == (diff > 1.0 or d[k] > 3.5)
    assert 0 < got.sum() < b
