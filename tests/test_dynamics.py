"""Bicycle and delta dynamics: scalar-formula references, exact inverse on feasible logs, real WOMD."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.womd.features import decode_scenario
from pipeline.womd.tfrecord import iter_records
from sim.dynamics import (
    DT,
    KinematicState,
    bicycle_forward,
    bicycle_inverse,
    delta_forward,
    delta_inverse,
    wrap_angle,
)


def _scalar_bicycle(x, y, yaw, vx, vy, a, k, dt=DT):
    """SPEC §2 bicycle formulas, one object, plain math (independent reference)."""
    a, k = max(-6.0, min(6.0, a)), max(-0.3, min(0.3, k))
    v = math.hypot(vx, vy)
    nx = x + vx * dt + 0.5 * a * math.cos(yaw) * dt * dt
    ny = y + vy * dt + 0.5 * a * math.sin(yaw) * dt * dt
    nyaw = (yaw + k * (v * dt + 0.5 * a * dt * dt) + math.pi) % (2 * math.pi) - math.pi
    nv = v + a * dt
    return nx, ny, nyaw, nv * math.cos(nyaw), nv * math.sin(nyaw)


def _random_state(rng, shape, dtype=torch.float64) -> KinematicState:
    yaw = rng.uniform(-math.pi, math.pi, shape)
    speed = rng.uniform(0.7, 25.0, shape)
    t = lambda a: torch.tensor(a, dtype=dtype)  # noqa: E731
    return KinematicState(t(rng.uniform(-500, 500, shape)), t(rng.uniform(-500, 500, shape)), t(yaw),
                          t(speed * np.cos(yaw)), t(speed * np.sin(yaw)))  # fmt: skip


def test_bicycle_forward_matches_scalar_formulas_for_any_batch_shape():
    rng = np.random.default_rng(0)
    s = _random_state(rng, (4, 5))
    action = torch.tensor(rng.uniform([-8, -0.4], [8, 0.4], (4, 5, 2)))  # some outside the range: clipped
    out = bicycle_forward(s, action)
    for i in range(4):
        for j in range(5):
            ref = _scalar_bicycle(*(float(getattr(s, f)[i, j]) for f in ("x", "y", "yaw", "vx", "vy")),
                                  float(action[i, j, 0]), float(action[i, j, 1]))  # fmt: skip
            got = [float(getattr(out, f)[i, j]) for f in ("x", "y", "yaw", "vx", "vy")]
            assert got == pytest.approx(ref, abs=1e-9)
    flat = bicycle_forward(KinematicState(*(getattr(s, f).reshape(-1) for f in ("x", "y", "yaw", "vx", "vy"))),
                           action.reshape(-1, 2))  # fmt: skip
    assert torch.equal(flat.x.reshape(4, 5), out.x)


def _rollout(s0: KinematicState, actions: torch.Tensor, step) -> list[KinematicState]:
    states = [s0]
    for t in range(actions.shape[-2]):
        states.append(step(states[-1], actions[..., t, :]))
    return states


def test_bicycle_inverse_recovers_a_feasible_log():
    rng = np.random.default_rng(1)
    s0 = _random_state(rng, (16,))
    actions = torch.tensor(rng.uniform([-1.5, -0.05], [1.5, 0.05], (16, 80, 2)))  # speeds stay > 0.6 m/s
    log = _rollout(s0, actions, bicycle_forward)
    valid = torch.ones(16, dtype=torch.bool)
    replay = [log[0]]
    for t in range(80):  # closed loop: the inverse is taken from the simulated state
        a = bicycle_inverse(replay[-1], log[t + 1], valid, valid)
        assert torch.allclose(a, actions[:, t], atol=1e-6)
        replay.append(bicycle_forward(replay[-1], a))
    err = torch.hypot(replay[-1].x - log[-1].x, replay[-1].y - log[-1].y)
    assert err.max() < 1e-3


def test_bicycle_inverse_rules_for_slow_and_invalid_steps():
    s = KinematicState(*(torch.tensor([0.0, 0.0, 0.0]) for _ in range(3)), torch.tensor([0.3, 5.0, 5.0]),
                       torch.zeros(3))  # fmt: skip
    nxt = KinematicState(torch.tensor([0.03, 0.5, 0.5]), torch.zeros(3), torch.tensor([0.5, 0.1, 0.1]),
                         torch.tensor([0.3, 5.0, 5.0]), torch.tensor([0.0, 0.5, 0.5]))  # fmt: skip
    valid = torch.tensor([True, True, False])
    a = bicycle_inverse(s, nxt, valid, torch.ones(3, dtype=torch.bool))
    assert a[0, 1] == 0  # v < 0.6: no curvature
    assert a[1, 1] == pytest.approx(math.atan2(0.5, 5.0) / (5.0 * DT + 0.5 * float(a[1, 0]) * DT**2), rel=1e-5)
    assert torch.equal(a[2], torch.zeros(2))  # invalid step: zero action


@pytest.fixture(scope="module")
def womd(womd_sample):
    ((_, data),) = list(iter_records(womd_sample))
    s = decode_scenario(data, "x")
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))  # noqa: E731
    state = KinematicState(t(s.tracks["x"]), t(s.tracks["y"]), wrap_angle(t(s.tracks["bbox_yaw"])),
                           t(s.tracks["velocity_x"]), t(s.tracks["velocity_y"]))  # fmt: skip
    return state, torch.from_numpy(s.valid)


def _at(state: KinematicState, t: slice) -> KinematicState:
    return KinematicState(*(getattr(state, f)[:, t] for f in ("x", "y", "yaw", "vx", "vy")))


def test_delta_inverse_then_forward_reproduces_the_real_log(womd):
    state, valid = womd
    now, nxt = _at(state, slice(0, 90)), _at(state, slice(1, 91))  # (A, 90): every step t -> t+1 at once
    both = valid[:, :90] & valid[:, 1:]
    action = delta_inverse(now, nxt, valid[:, :90], valid[:, 1:])
    feasible = both & (action[..., :2].abs() < 6.0).all(-1)
    out = delta_forward(now, action)
    err = torch.hypot(out.x - nxt.x, out.y - nxt.y)[feasible]
    assert feasible.sum() > 5000 and err.max() < 1e-3
    assert (wrap_angle(out.yaw - nxt.yaw)[feasible].abs() < 1e-6).all()


def test_bicycle_one_step_error_on_the_real_log(womd):
    """WOMD velocities are estimates, not exact derivatives: the bicycle reproduces the log only
    approximately (SPEC: up to ~0.5 m over an episode); one step is within a few centimetres."""
    state, valid = womd
    now, nxt = _at(state, slice(0, 90)), _at(state, slice(1, 91))
    moving = valid[:, :90] & valid[:, 1:] & (now.speed > 1.0) & (nxt.speed > 1.0)
    out = bicycle_forward(now, bicycle_inverse(now, nxt, valid[:, :90], valid[:, 1:]))
    err = torch.hypot(out.x - nxt.x, out.y - nxt.y)[moving]
    assert moving.sum() > 2000
    assert float(err.median()) < 0.03 and float(torch.quantile(err, 0.95)) < 0.12  # measured: 0.020, 0.091
