"""The `path` token layout (model/tokens.py): the route slots hold the SDC's logged path sampled at
fixed arc lengths from its projection, checked against the logged points themselves."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest
import torch

from model.tokens import PATH_OFFSETS, PATH_REMAINING_CLIP, TOKEN_TYPES, RouteMode, TokenLayout, observe
from pipeline.store.loader import ScenarioStore
from sim.config import SimConfig
from sim.env import Simulator

ROUTE = TokenLayout.for_dynamics("bicycle", layout="path").slices()["route"]


def _sim(store) -> Simulator:
    reader = ScenarioStore(store)
    return Simulator(reader.load("train", reader.ids("train")), SimConfig(dynamics="delta", end_on_arrival=False))


def _distance_to_log(sim: Simulator, b: int, xy: np.ndarray) -> np.ndarray:
    """Distance of world points (K, 2) to the SDC's logged polyline (a loop over segments: the reference)."""
    pts = sim.sdc_xy[b][sim.sdc_valid[b]].numpy().astype(np.float64)
    best = np.full(len(xy), np.inf)
    for a, c in itertools.pairwise(pts):
        ab = c - a
        u = np.clip(((xy - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(a + u[:, None] * ab - xy, axis=1))
    return best


def test_layout_records_and_defaults():
    paper, path = TokenLayout(), TokenLayout.for_dynamics("bicycle", layout="path")
    assert "route" not in paper.to_dict()  # the paper's records stay those of before
    assert path.route is RouteMode.PATH and path.counts["route"] == len(PATH_OFFSETS)
    assert TokenLayout(**path.to_dict()) == path and TokenLayout(**paper.to_dict()) == paper
    with pytest.raises(ValueError, match="route mode"):
        TokenLayout(route="spline")
    with pytest.raises(ValueError, match="increasing"):
        TokenLayout(route="path", path_offsets=(0.0, 2.0, 1.0))
    clock = TokenLayout.for_dynamics("bicycle", layout="path-clock")
    assert "clock" not in path.to_dict() and clock.to_dict()["clock"] is True  # older records unchanged
    assert TokenLayout(**clock.to_dict()) == clock and clock.name == "path-clock" and path.name == "path"
    with pytest.raises(ValueError, match="ego token"):
        TokenLayout(ego=False, clock=True)


def test_the_clock_reads_the_time_left_and_the_pace_to_the_routes_end(synth_store):
    """A standing SDC: the ego token's x is the time left to t = 90 and its y the route left over
    it, the route's length and the SDC's arc summed here from the logged points (a loop)."""
    sim = _sim(synth_store)
    layout = TokenLayout.for_dynamics("bicycle", layout="path-clock")
    ego = layout.slices()["ego"].start
    left = []  # route left from the SDC's logged point at t = 10 to the route's end [m], per scenario
    for b in range(sim.batch):
        valid = sim.sdc_valid[b].numpy()
        pts = sim.sdc_xy[b].numpy().astype(np.float64)[valid]
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        left.append(seg[int(valid[:11].sum()) - 1 :].sum())
    left = torch.tensor(left, dtype=torch.float32)
    state = sim.reset()
    for k in range(25):
        tok = observe(sim, state, layout).values[:, ego]
        time_left = (90 - 10 - k) * 0.1
        torch.testing.assert_close(tok[:, 1], torch.full_like(tok[:, 1], time_left))
        torch.testing.assert_close(tok[:, 2], (left / time_left).clamp(max=30.0), atol=2e-2, rtol=1e-3)
        state, _ = sim.step(state, torch.zeros(sim.batch, 3))  # delta dynamics: stand still
    plain = observe(sim, state, TokenLayout.for_dynamics("bicycle", layout="path")).values[:, ego]
    assert (plain[:, 1:3] == 0).all()  # without the clock x and y stay zero


def test_samples_lie_on_the_logged_path(synth_store):
    sim = _sim(synth_store)
    layout = TokenLayout.for_dynamics("bicycle", layout="path")
    state = sim.reset()
    for _ in range(20):
        state, _ = sim.step(state, sim.expert_action(state))
    tok = observe(sim, state, layout)
    route = tok.values[:, ROUTE]  # (B, K, 7)
    assert tok.mask[:, ROUTE].all() and (route[..., 0] == TOKEN_TYPES["route"]).all()
    at_sdc = route[:, PATH_OFFSETS.index(0.0)]
    assert at_sdc[:, 1:3].abs().max() < 0.05 and at_sdc[:, 5].abs().max() < 0.05  # on the log: x, y, yaw ≈ 0
    for b in range(sim.batch):
        ex, ey = state.xyz[b, sim.sdc[b], :2].tolist()
        yaw = float(state.yaw[b, sim.sdc[b]])
        c, s = np.cos(yaw), np.sin(yaw)
        local = route[b, :, 1:3].numpy().astype(np.float64)
        world = np.stack([ex + c * local[:, 0] - s * local[:, 1], ey + s * local[:, 0] + c * local[:, 1]], -1)
        left = route[b, :, 6].numpy()  # path left to the route's end [m]
        on_path = (left >= 0) & (left <= float(sim.route.length[b]))  # arc in [0, L]: not clamped to the ends
        assert _distance_to_log(sim, b, world[on_path]).max() < 0.05
        if on_path.sum() >= 3:  # consecutive samples' chords are at most their arc offsets apart
            chords = np.linalg.norm(np.diff(world[on_path], axis=0), axis=1)
            arcs = np.diff(np.asarray(PATH_OFFSETS)[on_path])
            assert (chords <= arcs + 1e-3).all() and (chords >= 0.8 * arcs).all()
        free = (np.abs(left[:-1]) < PATH_REMAINING_CLIP) & (np.abs(left[1:]) < PATH_REMAINING_CLIP)  # not clipped
        np.testing.assert_allclose(np.diff(left)[free], -np.diff(PATH_OFFSETS)[free], atol=1e-3)


def test_a_shifted_sdc_reads_its_lateral_error(synth_store):
    sim = _sim(synth_store)
    layout = TokenLayout.for_dynamics("bicycle", layout="path")
    state = sim.reset()
    b, s = sim.bidx, sim.sdc
    yaw = state.yaw[b, s]
    xyz = state.xyz.clone()
    xyz[b, s, 0] -= 1.0 * torch.sin(yaw)
    xyz[b, s, 1] += 1.0 * torch.cos(yaw)  # 1 m to the left of the log
    tok = observe(sim, replace(state, xyz=xyz), layout)
    moving = sim.sdc_speed[:, 10] > 1.0
    at_sdc = tok.values[:, ROUTE][:, PATH_OFFSETS.index(0.0)]
    torch.testing.assert_close(at_sdc[moving, 2], torch.full_like(at_sdc[moving, 2], -1.0), atol=0.05, rtol=0)


def test_past_the_end_the_path_continues_straight(synth_store):
    sim = _sim(synth_store)
    layout = TokenLayout.for_dynamics("bicycle", layout="path")
    state = sim.reset()
    end = sim.route.length
    state = replace(state, route_s=end + 5.0)  # as if 5 m past the route's end
    route = observe(sim, state, layout).values[:, ROUTE]
    left = route[..., 6]
    torch.testing.assert_close(left[:, 0], -(5.0 + torch.tensor(PATH_OFFSETS[0])).expand_as(left[:, 0]))
    far = route[:, -4:, 1:3]  # the last samples, all past the end: on one straight line
    d1, d2 = far[:, 1] - far[:, 0], far[:, 3] - far[:, 2]
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    assert (cross.abs() < 1e-2 * d1.norm(dim=-1) * d2.norm(dim=-1)).all()


@pytest.mark.parametrize("name", ["path", "path-clock"])
def test_embedding_in_the_path_layout_is_the_planners_observation_at_t10(synth_store, name):
    """`ecd embed` observes the log at t = 10 without a simulator; under the path layouts its tokens
    are still those of the simulator's own reset."""
    from pipeline.embed import _LogState

    reader = ScenarioStore(synth_store)
    sc = reader.load("train", reader.ids("train"))
    layout = TokenLayout.for_dynamics("bicycle", layout=name)
    sim = Simulator(sc, SimConfig())
    want = observe(sim, sim.reset(), layout)
    view = _LogState.at_current_step(sc)
    got = observe(view, view, layout)
    assert torch.equal(got.mask, want.mask)
    torch.testing.assert_close(got.values, want.values, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", ["path", "path-clock"])
def test_some_rows_alone_are_those_rows_of_the_whole_observation(synth_store, name):
    """`observe(..., rows)` (a truncated slot's last observation in PPO) samples the path and reads
    the clock of those rows alone, and gives exactly the rows of the whole batch's observation."""
    sim = _sim(synth_store)
    layout = TokenLayout.for_dynamics("bicycle", layout=name)
    state = sim.reset()
    for _ in range(15):
        state, _ = sim.step(state, torch.tensor([[0.4, 0.1, 0.01]]).expand(sim.batch, 3))
    rows = torch.tensor([sim.batch - 1, 0, sim.batch - 1])  # in any order, repeated
    whole, some = observe(sim, state, layout), observe(sim, state, layout, rows)
    assert torch.equal(some.values, whole.values[rows]) and torch.equal(some.mask, whole.mask[rows])
