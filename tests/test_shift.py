"""Ego-Shifting: deterministic per (scenario id, seed, mode), bounded, validated, planner-independent."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch
from simkit import constant_speed_track, edge_line, make_scenario

from pipeline.store.loader import ScenarioStore
from sim.config import SimConfig
from sim.env import NO_STEP, Simulator
from sim.errors import UserError
from sim.offroad import offroad, road_edge_mask
from sim.overlap import box_corners
from sim.shift import ShiftConfig, candidate_shifts, scenario_keys, standard_normals

BOTH = ShiftConfig(mode="both", max_xy=3.0, max_yaw=math.radians(15), seed=4)


def test_draws_depend_only_on_scenario_seed_and_mode():
    a = candidate_shifts(BOTH, ["s1", "s2", "s3"])
    b = candidate_shifts(BOTH, ["s3", "s1"])
    assert torch.equal(a[0], b[1]) and torch.equal(a[2], b[0])
    assert not torch.equal(a[0], candidate_shifts(ShiftConfig("both", 3.0, math.radians(15), seed=5), ["s1"])[0])
    # Common random numbers: a larger magnitude scales the same draws (before clipping).
    small = candidate_shifts(ShiftConfig("both", 1.0, math.radians(5), seed=4, sigma_fraction=0.01), ["s1"])
    large = candidate_shifts(ShiftConfig("both", 2.0, math.radians(10), seed=4, sigma_fraction=0.01), ["s1"])
    assert torch.allclose(2 * small, large, atol=1e-6)


def test_normals_are_standard_normal():
    z = standard_normals(scenario_keys([f"id{i}" for i in range(4000)], 0, "both"), 10).ravel()
    assert abs(z.mean()) < 0.02 and abs(z.std() - 1) < 0.02
    assert abs((np.abs(z) < 1).mean() - 0.6827) < 0.01  # the 1-sigma mass of a Gaussian


@pytest.mark.parametrize("mode", ["axis", "yaw", "both"])
def test_modes_and_bounds(mode):
    cfg = ShiftConfig(mode=mode, max_xy=2.0, max_yaw=math.radians(8), sigma_fraction=1.0)
    s = candidate_shifts(cfg, [f"id{i}" for i in range(500)])
    assert (s[..., :2].abs() <= 2.0).all() and (s[..., 2].abs() <= math.radians(8) + 1e-7).all()
    assert (s[..., :2] == 0).all() == (mode == "yaw")
    assert (s[..., 2] == 0).all() == (mode == "axis")
    assert (s.abs() == torch.tensor([2.0, 2.0, math.radians(8)])).any()  # clipping happens at sigma = max


def test_bad_settings_are_one_line_errors():
    for kw in ({"mode": "sideways"}, {"mode": "axis", "max_xy": 50.0}, {"mode": "yaw", "max_yaw": 3.0}):
        with pytest.raises(UserError):
            ShiftConfig(**kw)


def test_applied_shifts_are_valid_and_the_same_for_every_planner(synth_store):
    store = ScenarioStore(synth_store)
    sc = store.load("train", store.ids("train"))
    cfg = ShiftConfig(mode="both", max_xy=5.0, max_yaw=math.radians(20), seed=1)
    states = [
        Simulator(sc, SimConfig(dynamics=d, agents=a, shift=cfg)).reset()
        for d, a in (("bicycle", "log"), ("delta", "reactive"))
    ]
    assert torch.equal(states[0].shift, states[1].shift) and torch.equal(states[0].xyz, states[1].xyz)
    state = states[0]
    sim = Simulator(sc, SimConfig(shift=cfg))
    assert (state.shift_draw >= 0).any() and (state.shift.abs().sum(-1) > 0).any()
    log = sc.log
    b = sim.bidx
    s = sim.sdc
    # Position moved by R(yaw0)·(dx, dy); yaw turned by dyaw; velocity kept its norm and turned with it.
    yaw0 = log.yaw[b, s, 10]
    dx, dy, dyaw = state.shift.unbind(-1)
    moved = state.xyz[b, s, :2] - log.xyz[b, s, 10, :2]
    want = torch.stack([torch.cos(yaw0) * dx - torch.sin(yaw0) * dy, torch.sin(yaw0) * dx + torch.cos(yaw0) * dy], -1)
    assert torch.allclose(moved, want, atol=1e-4)
    assert torch.allclose(
        torch.remainder(state.yaw[b, s] - yaw0 - dyaw + math.pi, 2 * math.pi) - math.pi, torch.zeros(len(b)), atol=1e-5
    )
    v0, v1 = log.vel[b, s, 10], state.vel[b, s]
    assert torch.allclose(torch.linalg.vector_norm(v1, dim=-1), torch.linalg.vector_norm(v0, dim=-1), atol=1e-4)
    # Valid: no overlap (shapely) and not offroad (exhaustive search) in the shifted state.
    corners = box_corners(state.xyz[..., 0], state.xyz[..., 1], state.yaw, sim.length, sim.width)
    edge, prev = road_edge_mask(sc.roadgraph.type, sc.roadgraph.id, sc.roadgraph.valid)
    off = offroad(corners[b, s][:, None], state.xyz[b, s, 2][:, None], sc.roadgraph.xyz, sc.roadgraph.dir, edge, prev)
    for i in range(len(b)):
        if int(state.shift_draw[i]) == NO_STEP:
            continue
        ego = shapely.Polygon(corners[i, s[i]].numpy())
        for j in range(sim.slots):
            if j != s[i] and state.valid[i, j]:
                assert ego.intersection(shapely.Polygon(corners[i, j].numpy())).area < 1e-6
        assert not off[i, 0]


def test_boxed_in_sdc_keeps_its_unshifted_state():
    # Road 4 m wide, cars 0.2 m ahead and behind: every xy draw is offroad or overlapping.
    sdc = constant_speed_track(0.0, 0.0, 0.0, 0.0)
    ahead = constant_speed_track(4.7, 0.0, 0.0, 0.0)
    behind = constant_speed_track(-4.7, 0.0, 0.0, 0.0)
    edges = [edge_line(-30, 30, -2.0, True), edge_line(-30, 30, 2.0, False)]
    sc = make_scenario([sdc, ahead, behind], [(4.5, 2.0)] * 3, edges=edges)
    cfg = ShiftConfig(mode="both", max_xy=5.0, max_yaw=math.radians(20), sigma_fraction=1.0)
    state = Simulator(sc, SimConfig(shift=cfg)).reset()
    assert int(state.shift_draw[0]) == NO_STEP and (state.shift == 0).all()
    assert torch.equal(state.xyz[0, 0], sc.log.xyz[0, 0, 10])
    # With room to move, the same setting is accepted on some draw.
    free = make_scenario([sdc], [(4.5, 2.0)], edges=[edge_line(-30, 30, -8.0, True), edge_line(-30, 30, 8.0, False)])
    assert int(Simulator(free, SimConfig(shift=cfg)).reset().shift_draw[0]) >= 0
