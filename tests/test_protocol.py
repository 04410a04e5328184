"""The two evaluation protocols (issue 16): full-length episodes with AR@τ, AR[95:75] and the
nearest-log-point progress, against the end-at-arrival reading of the paper's text."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from simkit import constant_speed_track, edge_line, make_scenario

from sim.choices import Protocol
from sim.closed_loop import episode_flags, rates, rollout
from sim.config import SimConfig
from sim.env import Simulator
from sim.planners import ConstantVelocityPlanner, ExpertPlanner
from sim.protocol import ARRIVAL_THRESHOLDS, metrics, primary
from sim.route_progress import build_route, log_progress


def _arrive_then_collide():
    """The SDC's log drives at 10 m/s to x = 60 m (t = 50) and then stands; a parked car waits at
    x = 75 m. A constant-velocity SDC arrives (route progress > 0.9 near x = 55) and drives on into
    the parked car around t = 70."""
    sdc = constant_speed_track(0.0, 0.0, 0.0, 10.0)
    sdc[60:, 0], sdc[60:, 3] = sdc[59, 0], 0.0
    parked = constant_speed_track(75.0, 0.0, 0.0, 0.0)
    edges = [edge_line(-20, 200, -6.0, True), edge_line(-20, 200, 6.0, False)]
    return make_scenario([sdc, parked], [(4.5, 2.0), (4.5, 2.0)], edges=edges)


def _flags(protocol: Protocol, planner=None):
    sc = _arrive_then_collide()
    sim = Simulator(sc, SimConfig(dynamics="bicycle", end_on_arrival=protocol.end_on_arrival))
    return episode_flags(rollout(sim, planner or ConstantVelocityPlanner()).final)


def test_arriving_then_colliding_counts_as_arrived_only_at_arrival():
    old = _flags(Protocol.END_AT_ARRIVAL)
    assert bool(old["arrived"][0]) and not bool(old["collision"][0]) and int(old["steps"][0]) < 80
    assert rates(old, Protocol.END_AT_ARRIVAL)["AR"] == 100.0
    new = _flags(Protocol.FULL_EPISODE)
    assert int(new["steps"][0]) == 80 and bool(new["collision"][0])  # the whole episode is played
    assert float(new["log_progress_max"][0]) == 1.0  # it did get there...
    r = rates(new, Protocol.FULL_EPISODE)
    assert r["AR[95:75]"] == 0.0 and r["AR90"] == 0.0 and r["CR"] == 100.0  # ...but crashed afterwards
    assert r["PR"] == 100.0


def test_the_expert_scores_100_under_both():
    for protocol in Protocol:
        sc = _arrive_then_collide()
        sim = Simulator(sc, SimConfig(dynamics="delta", end_on_arrival=protocol.end_on_arrival))
        r = rates(episode_flags(rollout(sim, ExpertPlanner("delta")).final), protocol)
        assert r[primary(protocol).name] == 100.0 and r["OR"] == 0.0 and r["CR"] == 0.0


def test_ar_thresholds_and_their_mean():
    """AR@τ counts progress strictly above τ at some step; AR[95:75] is the mean of the five."""
    sc = _arrive_then_collide()
    sim = Simulator(sc, SimConfig(dynamics="bicycle", end_on_arrival=False))
    state = sim.reset()
    for p, want in ((0.80, [1, 0, 0, 0, 0]), (0.85, [1, 1, 0, 0, 0]), (0.951, [1, 1, 1, 1, 1]), (0.7, [0] * 5)):
        s = replace(state, log_progress_max=torch.tensor([p]))
        f = episode_flags(s)
        got = [int(f[f"ar{round(t * 100)}"][0]) for t in ARRIVAL_THRESHOLDS]
        assert got == want, (p, got)
        assert float(f["ar_mean"][0]) == pytest.approx(sum(want) / 5)


def test_log_progress_by_hand():
    """L = 100 m along x; the nearest logged point decides d_rem; within 3 m of the end: 1."""
    xy = torch.zeros(1, 91, 2)
    xy[0, :, 0] = torch.linspace(0, 100, 91)
    route = build_route(xy, torch.ones(1, 91, dtype=torch.bool))
    at = lambda x, y=0.0: float(log_progress(route, torch.tensor([[x, y]]))[0])  # noqa: E731
    step = 100 / 90
    assert at(10 * step) == pytest.approx(10 / 90, abs=1e-6)  # at t = 10 progress is already 1/9
    assert at(45 * step + 0.3, 7.0) == pytest.approx(45 / 90, abs=1e-6)  # off the path: the nearest point
    assert at(97.5) == 1.0 and at(120.0) == 1.0
    short = build_route(xy * 0.02, torch.ones(1, 91, dtype=torch.bool))  # a 2 m log: always complete
    assert float(log_progress(short, torch.tensor([[0.0, 0.0]]))[0]) == 1.0


def test_metric_tables_follow_the_papers_column_order():
    assert [m.name for m in metrics("full-episode")] == ["AR[95:75]", "AR90", "OR", "CR", "PR"]
    assert [m.name for m in metrics("end-at-arrival")] == ["AR", "OR", "CR", "PR"]
    with pytest.raises(Exception, match="unknown protocol 'x'"):
        metrics("x")


def test_episode_columns_agree_with_a_loop_reference():
    """AR@τ from the per-step log progress of a recorded rollout, recomputed in a loop."""
    sc = _arrive_then_collide()
    sim = Simulator(sc, SimConfig(dynamics="bicycle", end_on_arrival=False))
    r = rollout(sim, ConstantVelocityPlanner())
    prog = r.steps["log_progress"][0].numpy()
    hit = r.steps["overlap"][0].numpy().any() or r.steps["offroad"][0].numpy().any()
    f = episode_flags(r.final)
    for tau in ARRIVAL_THRESHOLDS:
        assert bool(f[f"ar{round(tau * 100)}"][0]) == (bool((prog > tau).any()) and not hit)
    assert float(f["log_progress"][0]) == pytest.approx(float(prog[-1]))
    assert np.isclose(float(f["log_progress_max"][0]), prog.max())


def test_the_idm_planner_stops_at_its_route_end():
    """Full-length episodes see what a planner does after arriving: the IDM planner brakes for the
    end of its route (a stop line) and stands there, short of the parked car."""
    from sim.planners import IdmPlanner

    sc = _arrive_then_collide()
    sim = Simulator(sc, SimConfig(dynamics="bicycle", end_on_arrival=False))
    r = rollout(sim, IdmPlanner("bicycle"))
    x_end = float(sc.log.xyz[0, 0, 59, 0])
    x = float(r.final.xyz[0, 0, 0])
    assert x_end - 3.0 <= x <= x_end + 0.5 and float(r.final.vel[0, 0].norm()) < 0.2
    assert rates(episode_flags(r.final))["AR[95:75]"] == 100.0
