"""The intention classifier: hand-made paths of every class (both turn signs), and a NumPy loop
reference written from the published definition (np.interp resampling, as the authors' code does)
on random paths and the real WOMD sample."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sim.intention import INTENTIONS, Intention, classify, path_curvature, sdc_intention

T = 91


def _arc_path(radius: float, turn: float, lead: float = 10.0, speed_len: float | None = None):
    """A straight lead-in of `lead` m, then an arc of `radius` turning by `turn` rad (+ left),
    sampled at 91 steps evenly in arc length. Returns xy (T, 2), yaw (T,)."""
    arc_len = abs(turn) * radius
    total = lead + arc_len if speed_len is None else speed_len
    s = np.linspace(0.0, total, T)
    xy, yaw = np.zeros((T, 2)), np.zeros(T)
    for i, si in enumerate(s):
        if si <= lead or turn == 0:
            xy[i], yaw[i] = (si, 0.0), 0.0
            continue
        phi = (si - lead) / radius * math.copysign(1.0, turn)
        cx, cy = lead, math.copysign(radius, turn)
        xy[i] = (cx + radius * math.sin(abs(phi)), cy - math.copysign(radius, turn) * math.cos(phi))
        yaw[i] = phi
    return xy, yaw


def _classify_one(xy, yaw, valid=None) -> Intention:
    valid = np.ones(len(xy), bool) if valid is None else valid
    t = lambda a, dt=torch.float32: torch.tensor(np.asarray(a)[None], dtype=dt)  # noqa: E731
    return Intention(int(classify(t(xy), t(yaw), t(valid, torch.bool))[0]))


@pytest.mark.parametrize(
    ("radius", "turn", "want"),
    [
        (1e9, 0.0, Intention.STRAIGHT),
        (8.0, math.pi / 2, Intention.TURNING_LEFT),  # κ = 0.125
        (8.0, -math.pi / 2, Intention.TURNING_RIGHT),
        (4.0, math.pi, Intention.U_TURN_LEFT),  # κ = 0.25
        (4.0, -math.pi, Intention.TURNING_RIGHT),  # a right U-turn counts as a right turn
        (20.0, 0.6, Intention.TURNING_LEFT),  # κ = 0.05 with a heading change of 0.6 rad > 0.2
        (20.0, -0.6, Intention.TURNING_RIGHT),
        (20.0, 0.1, Intention.STRAIGHT),  # κ = 0.05 but a heading change of 0.1 rad
        (50.0, 0.5, Intention.STRAIGHT),  # κ = 0.02: below the straight threshold
    ],
)
def test_hand_made_paths(radius, turn, want):
    xy, yaw = (np.stack([np.linspace(0, 60, T), np.zeros(T)], 1), np.zeros(T)) if turn == 0 else _arc_path(radius, turn)
    assert _classify_one(xy, yaw) is want


def test_curvature_of_an_arc_is_one_over_the_radius():
    xy, _ = _arc_path(8.0, math.pi / 2)
    _, kappa, sign = path_curvature(torch.tensor(xy[None]), torch.ones(1, T, dtype=torch.bool))
    assert float(kappa[0]) == pytest.approx(1 / 8.0, rel=0.03) and float(sign[0]) == 1.0


def test_stationary_and_invalid_steps():
    parked = np.cumsum(np.full((T, 2), 0.02), axis=0)  # 2.5 m in all: shorter than 3 m
    assert _classify_one(parked, np.zeros(T)) is Intention.STATIONARY
    xy = np.stack([np.linspace(0, 60, T), np.zeros(T)], 1)
    valid = np.ones(T, bool)
    valid[40:50] = False
    xy[40:50] = -1.0  # Waymax's fill value where invalid: skipped, so still straight
    assert _classify_one(xy, np.zeros(T), valid) is Intention.STRAIGHT
    assert INTENTIONS == ("stationary", "straight", "turning_left", "turning_right", "u_turn_left")


def _reference(xy: np.ndarray, yaw: np.ndarray) -> tuple[str, float]:
    """The published definition, one path at a time, in NumPy."""
    length = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
    if length < 3:
        return "stationary", -1.0
    n = int(length)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]) / length
    f = np.linspace(0, 1, n)
    pts = np.stack([np.interp(f, cum, xy[:, 0]), np.interp(f, cum, xy[:, 1])], 1)
    d = np.diff(pts, axis=0)
    seg = np.linalg.norm(d, axis=1)
    tan = d / seg[:, None]
    ang = np.arccos(np.clip((tan[:-1] * tan[1:]).sum(1), -1, 1))
    curv = ang / seg[:-1]
    i = int(np.argmax(curv))
    kappa = round(float(curv[i]), 2)
    sign = np.sign(tan[i, 0] * tan[i + 1, 1] - tan[i, 1] * tan[i + 1, 0])
    diff = round(abs(float(yaw[0] - yaw[-1])), 2)
    if (0.03 < kappa < 0.18 and diff > 0.2) or 0.1 < kappa < 0.18:
        kind = "turning"
    elif kappa >= 0.18:
        kind = "u_turn"
    else:
        return "straight", kappa
    if sign < 0:
        return "turning_right", kappa
    return ("turning_left" if kind == "turning" else "u_turn_left"), kappa


def test_batched_classifier_equals_the_loop_reference_on_random_paths():
    rng = np.random.default_rng(0)
    xys, yaws = [], []
    for _ in range(200):
        heading = np.cumsum(rng.normal(0, rng.choice([0.002, 0.02, 0.06]), T)) + rng.uniform(-3, 3)
        step = rng.choice([0.01, 0.1, 0.5, 1.0]) * rng.uniform(0.2, 1.5, T)
        xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1) * step[:, None], axis=0)
        xys.append(xy)
        yaws.append(heading)
    xy, yaw = np.stack(xys), np.stack(yaws)
    got = classify(torch.tensor(xy), torch.tensor(yaw), torch.ones(len(xy), T, dtype=torch.bool))
    _, kappa, _ = path_curvature(torch.tensor(xy), torch.ones(len(xy), T, dtype=torch.bool))
    want = [_reference(a, b) for a, b in zip(xy, yaw, strict=True)]
    labels = [INTENTIONS[int(c)] for c in got]
    assert labels == [w[0] for w in want]
    assert len(set(labels)) >= 4  # the random paths cover most classes
    np.testing.assert_allclose(np.round(kappa.numpy(), 2), [w[1] for w in want], atol=1e-9)


def test_the_real_womd_sample(womd_sample, tmp_path):
    from pipeline.store.ingest_jobs import IngestConfig, run
    from pipeline.store.loader import ScenarioStore

    run(IngestConfig(sources=(str(womd_sample),), out=tmp_path / "s", split="val"))
    reader = ScenarioStore(tmp_path / "s")
    sc = reader.load("val", reader.ids("val"))
    sdc = int(sc.objects.sdc_index[0])
    valid = sc.log.valid[0, sdc].numpy()
    xy, yaw = sc.log.xyz[0, sdc, :, :2].double().numpy()[valid], sc.log.yaw[0, sdc].double().numpy()[valid]
    assert INTENTIONS[int(sdc_intention(sc)[0])] == _reference(xy, yaw)[0]
