"""The mirror test (issue 39): the world mirrored left-right (y -> -y) must mirror the observation
tokens, the expert's and the tracker's actions and the intention class exactly. A sign or frame
defect in tokens, labels or dynamics that favoured one turning direction would break it.

Real WOMD (the tf.Example sample) and synthetic scenarios with turns in both directions.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from model.tokens import TOKEN_TYPES, TokenLayout, observe
from pipeline.store.loader import ScenarioStore
from sim.config import SimConfig
from sim.dynamics import wrap_angle
from sim.env import Simulator
from sim.expert import log_actions
from sim.intention import INTENTIONS, sdc_intention
from sim.scenario import RectSegments, Scenario
from sim.tracker import tracker_action

YAW = 5  # token columns: type, x, y, w, h, yaw, attr
Y = 2


def _flip_y(xyz: torch.Tensor) -> torch.Tensor:
    return torch.cat([xyz[..., :1], -xyz[..., 1:2], xyz[..., 2:]], dim=-1)


def _flip_rects(r: RectSegments) -> RectSegments:
    rect = r.rect.clone()
    rect[..., 1], rect[..., 4] = -rect[..., 1], wrap_angle(-rect[..., 4])
    return replace(r, rect=torch.where(r.valid[..., None], rect, r.rect))


def mirror(sc: Scenario) -> Scenario:
    """The scenario reflected in the world's x axis: every y, heading, y-velocity and y-direction negated."""
    log = replace(sc.log, xyz=_flip_y(sc.log.xyz), yaw=wrap_angle(-sc.log.yaw), vel=_flip_y(sc.log.vel))
    rg = replace(sc.roadgraph, xyz=_flip_y(sc.roadgraph.xyz), dir=_flip_y(sc.roadgraph.dir))
    lights = replace(sc.traffic_lights, xyz=_flip_y(sc.traffic_lights.xyz))
    return replace(sc, log=log, roadgraph=rg, traffic_lights=lights, route=_flip_rects(sc.route),
                   road_edges=_flip_rects(sc.road_edges))  # fmt: skip


def _mirrored_tokens(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    out = values.clone()
    side = values[..., 0] != TOKEN_TYPES["ego"]  # the ego token's y is 0, or the clock's pace (not a side)
    out[..., Y] = torch.where(side, -out[..., Y], out[..., Y])
    out[..., YAW] = wrap_angle(-out[..., YAW])
    return torch.where(mask[..., None], out, values)


def _features(values: torch.Tensor) -> torch.Tensor:
    """(..., 8) the token's numbers with its yaw as (cos, sin), so that distances ignore the wrap."""
    yaw = values[..., YAW]
    return torch.cat([values[..., :YAW], torch.cos(yaw)[..., None], torch.sin(yaw)[..., None], values[..., 6:]], -1)


def _assert_same_tokens(got: torch.Tensor, want: torch.Tensor, mask: torch.Tensor, atol: float = 2e-4) -> None:
    """Slot for slot equal, except that tokens at equal distance from the SDC (to float precision:
    the replays' poses differ in the last bits) may trade slots: each row's tokens as a set then."""
    a, b = _features(got), _features(want)
    close = ((a - b).abs() <= atol).all(-1) | ~mask  # (B, N)
    for row in torch.nonzero(~close.all(-1)).flatten().tolist():
        on = mask[row]
        gap = torch.cdist(a[row][on], b[row][on], p=float("inf"))  # (K, K) largest attribute difference
        assert (gap.min(0).values <= atol).all() and (gap.min(1).values <= atol).all(), f"row {row}"
    assert (~close).sum() <= 0.01 * mask.sum()  # trades are rare


def _scenarios(store) -> Scenario:
    reader = ScenarioStore(store)
    split = reader.splits[0]
    return reader.load(split, reader.ids(split))


@pytest.fixture(params=["womd", "synth"])
def scenario(request, womd_store, synth_store) -> Scenario:
    return _scenarios(womd_store if request.param == "womd" else synth_store)


@pytest.mark.parametrize("name", ["paper", "path", "path-clock"])
def test_tokens_mirror(scenario, name):
    layout = TokenLayout.for_dynamics("bicycle", layout=name)
    # Episodes must not end: the offroad metric reads which side of a road-edge polyline the road is on
    # from the polyline's direction, which a reflection reverses, so arrival (no offroad) differs.
    config = SimConfig(dynamics="delta", agents="log", end_on_arrival=False)
    sims = [Simulator(s, config) for s in (scenario, mirror(scenario))]
    states = [sim.reset() for sim in sims]
    for _ in range(30):  # through the first three seconds of the log, replayed exactly
        tok, tok_m = (observe(sim, st, layout) for sim, st in zip(sims, states, strict=True))
        assert torch.equal(tok.mask, tok_m.mask)  # the same number of tokens of each type is kept
        _assert_same_tokens(tok_m.values, _mirrored_tokens(tok.values, tok.mask), tok.mask)
        assert (tok.values[..., 0][tok.mask] == TOKEN_TYPES["road"]).any()
        states = [sim.step(st, sim.expert_action(st))[0] for sim, st in zip(sims, states, strict=True)]


def test_expert_actions_mirror(scenario):
    bicycle, ok = log_actions(scenario.log, "bicycle")
    bicycle_m, ok_m = log_actions(mirror(scenario).log, "bicycle")
    assert torch.equal(ok, ok_m)
    torch.testing.assert_close(bicycle_m[..., 0], bicycle[..., 0], atol=1e-4, rtol=1e-5)  # a
    torch.testing.assert_close(bicycle_m[..., 1], -bicycle[..., 1], atol=1e-5, rtol=1e-5)  # κ
    assert (bicycle[..., 1][ok].abs() > 0.01).any()  # the scenarios turn
    delta, _ = log_actions(scenario.log, "delta")
    delta_m, _ = log_actions(mirror(scenario).log, "delta")
    torch.testing.assert_close(delta_m * delta_m.new_tensor([1.0, -1.0, -1.0]), delta, atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("dynamics", ["bicycle", "delta"])
def test_tracker_mirrors_off_the_log(scenario, dynamics):
    """From a state shifted off the log (0.8 m left, 0.1 rad), the mirrored world's tracker action is
    the mirror of the original's: a correction to the right becomes one to the left."""
    flip = torch.tensor([1.0, -1.0] if dynamics == "bicycle" else [1.0, -1.0, -1.0])
    actions = []
    for sign, sc in ((1.0, scenario), (-1.0, mirror(scenario))):
        sim = Simulator(sc, SimConfig(dynamics=dynamics, agents="log"))
        st = sim.reset()
        b, s = sim.bidx, sim.sdc
        yaw = st.yaw[b, s]
        xyz = st.xyz.clone()
        xyz[b, s, 0] -= sign * 0.8 * torch.sin(yaw)
        xyz[b, s, 1] += sign * 0.8 * torch.cos(yaw)
        new_yaw = st.yaw.clone()
        new_yaw[b, s] = wrap_angle(yaw + sign * 0.1)
        actions.append(tracker_action(sim, replace(st, xyz=xyz, yaw=new_yaw), dynamics))
    torch.testing.assert_close(actions[1] * flip, actions[0], atol=1e-4, rtol=1e-4)
    moving = Simulator(scenario, SimConfig(dynamics=dynamics)).sdc_speed[:, 10] > 1.0
    if dynamics == "bicycle":  # shifted left and turned left: it steers right
        assert (actions[0][moving, 1] < 0).all()


def test_intention_mirrors(synth_store):
    sc = _scenarios(synth_store)
    names = [INTENTIONS[int(c)] for c in sdc_intention(sc)]
    mirrored = [INTENTIONS[int(c)] for c in sdc_intention(mirror(sc))]
    swap = {"turning_left": "turning_right", "turning_right": "turning_left"}
    assert {"turning_left", "turning_right", "u_turn_left"} & set(names)  # a turn to mirror
    for a, b in zip(names, mirrored, strict=True):
        if a == "u_turn_left":  # a mirrored left U-turn is a right U-turn, which counts as turning_right
            assert b == "turning_right"
        else:
            assert b == swap.get(a, a)
