"""IDM agents: free-road law, lead following in a hand-built lane, lead search = exhaustive search."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from simkit import constant_speed_track, make_scenario

from sim.closed_loop import rollout
from sim.config import SimConfig
from sim.env import Simulator
from sim.idm import IdmParams, build_paths, find_leads, idm_acceleration, path_pose
from sim.overlap import box_corners, boxes_overlap
from sim.planners import ConstantVelocityPlanner, ExpertPlanner


def _reactive(sc, lookahead=10.0):
    return Simulator(sc, SimConfig(agents="reactive", idm=IdmParams(lookahead=lookahead)))


def test_free_road_acceleration_follows_the_idm_law():
    # SDC far away (behind, other lane); the IDM car alone on a straight road at 10 m/s.
    sdc = constant_speed_track(-200.0, 50.0, 0.0, 5.0)
    car = constant_speed_track(0.0, 0.0, 0.0, 10.0)
    sim = _reactive(make_scenario([sdc, car], [(4.5, 2.0), (4.5, 2.0)]))
    state = sim.reset()
    assert sim.idm_mask[0].tolist() == [False, True]
    v = 10.0
    for _ in range(20):
        state, _ = sim.step(state, ConstantVelocityPlanner().act(sim, state))
        v = v + 2.0 * (1 - (v / 30.0) ** 4) * 0.1  # a·(1 − (v/v0)^4), dt = 0.1
        assert float(state.idm_v[0, 1]) == pytest.approx(v, rel=1e-5)
        assert float(torch.linalg.vector_norm(state.vel[0, 1])) == pytest.approx(v, rel=1e-5)
    # It moved along its own logged path (y = 0, heading 0) by the trapezoid of its speeds.
    assert float(state.xyz[0, 1, 1]) == pytest.approx(0.0, abs=1e-5)
    assert float(state.yaw[0, 1]) == pytest.approx(0.0, abs=1e-6)


def test_idm_law_with_a_lead_matches_the_formula():
    p = IdmParams()
    v, v_lead, gap = torch.tensor([12.0]), torch.tensor([8.0]), torch.tensor([20.0])
    s_star = 2.0 + max(0.0, 12 * 2.0 + 12 * (12 - 8) / (2 * np.sqrt(2.0 * 4.0)))
    want = 2.0 * (1 - (12 / 30) ** 4 - (s_star / 20.0) ** 2)
    got = idm_acceleration(v, v_lead, gap, torch.tensor([True]), p)
    assert float(got) == pytest.approx(want, rel=1e-6)


@pytest.mark.parametrize(("lead_speed", "lookahead"), [(5.0, 60.0), (0.0, 40.0), (0.0, 10.0)])
def test_following_a_slower_or_stopped_lead_never_collides(lead_speed, lookahead):
    # Lane y = 0: the IDM follower at 15 m/s, 45 m behind a log-replayed lead. The SDC (the lead)
    # replays its log through the delta expert; the follower must brake behind it.
    lead = constant_speed_track(45.0, 0.0, 0.0, lead_speed)
    follower = constant_speed_track(0.0, 0.0, 0.0, 15.0)  # its log would drive through the lead
    sc = make_scenario([lead, follower], [(4.5, 2.0), (4.5, 2.0)], sdc=0)
    cfg = SimConfig(dynamics="delta", agents="reactive", idm=IdmParams(lookahead=lookahead), end_on_arrival=False)
    sim = Simulator(sc, cfg)
    r = rollout(sim, ExpertPlanner(sim.config.dynamics), record=True)
    tr = r.trace
    boxes = box_corners(
        tr.xyz[0, :, :, 0],
        tr.xyz[0, :, :, 1],
        tr.yaw[0],
        sim.length[0, :, None].expand(-1, tr.yaw.shape[-1]),
        sim.width[0, :, None].expand(-1, tr.yaw.shape[-1]),
    )
    assert not boxes_overlap(boxes[0], boxes[1]).any()
    gap = tr.xyz[0, 0, :, 0] - tr.xyz[0, 1, :, 0] - 4.5
    assert float(gap.min()) > 0.0
    if lead_speed > 0:  # settles behind the lead at the lead's speed
        assert float(r.final.idm_v[0, 1]) == pytest.approx(lead_speed, abs=0.5)
    else:
        assert float(r.final.idm_v[0, 1]) < 0.5  # (nearly) stopped, creeping towards s0
        if lookahead >= 40:  # a long look-ahead stops it smoothly, at about s0 = 2 m
            assert 1.0 < float(gap[-1]) < 4.0


def test_objects_overlapping_at_t0_stay_on_log_replay():
    sdc = constant_speed_track(-100.0, 30.0, 0.0, 5.0)
    a = constant_speed_track(0.0, 0.0, 0.0, 3.0)
    b = constant_speed_track(1.0, 0.5, 0.2, 3.0)  # overlaps a at t = 0
    c = constant_speed_track(0.0, 10.0, 0.0, 3.0)
    sim = _reactive(make_scenario([sdc, a, b, c], [(4.5, 2.0)] * 4))
    assert sim.idm_mask[0].tolist() == [False, False, False, True]
    state = sim.reset()
    for _ in range(10):
        state, _ = sim.step(state, ConstantVelocityPlanner().act(sim, state))
    t = int(state.t[0])
    assert torch.equal(state.xyz[0, 1:3], sim.scenario.log.xyz[0, 1:3, t])


def test_paths_interpolate_the_log():
    rng = np.random.default_rng(2)
    xy = torch.tensor(np.cumsum(rng.uniform(0, 1, (2, 3, 91, 2)), axis=2), dtype=torch.float32)
    yaw = torch.tensor(rng.uniform(-1, 1, (2, 3, 91)), dtype=torch.float32)
    valid = torch.tensor(rng.uniform(size=(2, 3, 91)) > 0.2)
    paths = build_paths(xy, yaw, valid)
    # At each logged step's own arc length the path gives back the logged point.
    pos, _ = path_pose(paths, paths.time_arc[..., 50])
    ok = valid[..., 50]
    assert torch.allclose(pos[ok], xy[..., 50, :][ok], atol=1e-4)


def test_filtered_lead_search_equals_exhaustive():
    rng = np.random.default_rng(3)
    b, a = 6, 40
    xy = torch.tensor(rng.uniform(-30, 30, (b, a, 2)), dtype=torch.float32)
    yaw = torch.tensor(rng.uniform(-np.pi, np.pi, (b, a)), dtype=torch.float32)
    vel = torch.tensor(rng.normal(0, 5, (b, a, 2)), dtype=torch.float32)
    length = torch.tensor(rng.uniform(0.5, 12, (b, a)), dtype=torch.float32)
    width = torch.tensor(rng.uniform(0.5, 3, (b, a)), dtype=torch.float32)
    for lookahead, share in ((10.0, 0.9), (25.0, 0.9), (25.0, 0.3)):  # 0.3: mostly padding slots
        valid = torch.tensor(rng.uniform(size=(b, a)) < share)
        follower = valid & torch.tensor(rng.uniform(size=(b, a)) > 0.3)
        fast = find_leads(xy, yaw, vel, length, width, valid, follower, lookahead)
        full = find_leads(xy, yaw, vel, length, width, valid, follower, lookahead, exhaustive=True)
        assert fast[0].sum() > 5
        for f, e in zip(fast, full, strict=True):
            assert torch.equal(f, e)
