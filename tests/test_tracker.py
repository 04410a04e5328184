"""The corrective tracker (sim/tracker.py) and the corrective replays it labels (pipeline/tokens/shards.py)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from tokenkit import LAYOUT

from pipeline.store.loader import ScenarioStore
from pipeline.tokens.shards import tokenise_chunk, write_tokens
from pipeline.util.input_error import InputError
from pipeline.util.replays import Replays
from sim.config import SimConfig
from sim.dynamics import wrap_angle
from sim.env import Simulator
from sim.expert import log_actions
from sim.planners import ExpertPlanner
from sim.tracker import TrackerGains, TrackerPlanner, lateral_error, past_end, tracker_action


def _scenarios(store):
    reader = ScenarioStore(store)
    return reader.load("train", reader.ids("train"))


def test_on_the_log_the_tracker_gives_the_log_labels(synth_store):
    """Replaying the log exactly, the tracker's bicycle action at every moving step is the log's own
    label up to the path's interpolation between logged points."""
    sc = _scenarios(synth_store)
    sim = Simulator(sc, SimConfig(dynamics="delta", agents="log", end_on_arrival=False))
    labels, ok = log_actions(sc.log, "bicycle")
    labels, ok = labels[sim.bidx, sim.sdc], ok[sim.bidx, sim.sdc]  # (B, T-1, 2)
    state = sim.reset()
    gaps, moving = [], []
    for t in range(10, 80):
        got = tracker_action(sim, state, "bicycle")
        gaps.append((got - labels[:, t]).abs())
        moving.append(ok[:, t] & (sim.sdc_speed[:, t] > 2.0))
        assert lateral_error(sim, state)[0].abs().max() < 1e-3  # on the log: no lateral error
        state, _ = sim.step(state, sim.expert_action(state))
    gap = torch.stack(gaps, 1)[torch.stack(moving, 1)]  # (M, 2)
    assert gap.shape[0] > 100
    assert gap[:, 1].median() < 2e-3 and gap[:, 0].median() < 0.2  # κ [1/m], a [m/s²]


def _shifted(sim: Simulator, state, lateral: float, dyaw: float = 0.0):
    b, s = sim.bidx, sim.sdc
    yaw = state.yaw[b, s]
    xyz, new_yaw = state.xyz.clone(), state.yaw.clone()
    xyz[b, s, 0] -= lateral * torch.sin(yaw)
    xyz[b, s, 1] += lateral * torch.cos(yaw)
    new_yaw[b, s] = wrap_angle(yaw + dyaw)
    return replace(state, xyz=xyz, yaw=new_yaw)


@pytest.mark.parametrize("dynamics", ["bicycle", "delta"])
def test_the_tracker_returns_to_the_path_and_the_expert_does_not(synth_store, dynamics):
    """From 1 m left of the log, the tracker is back within 0.15 m after 4 s of driving; the one-step
    expert restores the logged heading only and stays about 1 m off (bicycle)."""
    sc = _scenarios(synth_store)
    sim = Simulator(sc, SimConfig(dynamics=dynamics, agents="log", end_on_arrival=False))
    moving = sim.sdc_speed[:, 10:50].min(1).values > 3.0
    assert moving.sum() >= 2
    for planner, bound in ((TrackerPlanner(dynamics), 0.15), (ExpertPlanner(dynamics), None)):
        state = _shifted(sim, sim.reset(), 1.0)
        for _ in range(40):
            state, _ = sim.step(state, planner.act(sim, state))
        e = lateral_error(sim, state)[0][moving].abs()
        if bound is not None:
            assert (e < bound).all(), e
        elif dynamics == "bicycle":
            assert (e > 0.5).all(), e


def test_with_stop_decel_the_tracker_stands_at_the_route_end(synth_store):
    """Its clock 3 s ahead of the log's, the tracker reaches the route's end early: with stop_decel
    (4 m/s²) it stands at rest within its braking distance past the end; without, it drives on."""
    sc = _scenarios(synth_store)
    sim = Simulator(sc, SimConfig(dynamics="bicycle", agents="log", end_on_arrival=False))
    moving = sim.sdc_speed[:, 60:90].min(1).values > 3.0  # still driving at the log's end
    assert moving.any()
    ends = {}
    for decel in (0.0, 4.0):
        planner = TrackerPlanner(gains=TrackerGains(stop_decel=decel), lead=30)
        state = sim.reset()
        for _ in range(80):
            state, _ = sim.step(state, planner.act(sim, state))
        ends[decel] = (past_end(sim, state), sim.route.length - state.route_s, sim.sdc_state(state).speed)
    beyond, _, _ = ends[0.0]
    assert (beyond[moving] > 5.0).all()
    driven_on = beyond
    beyond, _, speed = ends[4.0]
    braking = sim.sdc_speed[:, 89] ** 2 / (2 * 4.0)  # m to a stand from the log's last speed
    reached = moving & (driven_on > braking + 5.0)  # past the end early enough to stop in time
    assert reached.any()
    assert (speed[reached] < 0.1).all() and (beyond[reached] < braking[reached] + 2.0).all()
    assert (beyond[reached] > 1.0).any()  # braking from the end on: past it
    # stop_ahead: braking before the end, so as to stand at it (not v²/2b beyond)
    planner = TrackerPlanner(gains=TrackerGains(stop_decel=4.0, stop_ahead=True), lead=30)
    state = sim.reset()
    for _ in range(80):
        state, _ = sim.step(state, planner.act(sim, state))
    beyond, left, speed = past_end(sim, state), sim.route.length - state.route_s, sim.sdc_state(state).speed
    assert (speed[reached] < 0.1).all() and (beyond[reached] < 0.5).all() and (left[reached] < 2.0).all()


@pytest.mark.slow
def test_replays_rows_labels_and_determinism(synth_store, tmp_path):
    reader = ScenarioStore(synth_store)
    ids = reader.ids("train")
    plain = tokenise_chunk(reader, "train", ids, "bicycle", LAYOUT, "cpu")
    assert "replay" not in plain.column_names  # the log alone: the format of before
    replays = Replays(count=2, seed=3)
    table = tokenise_chunk(reader, "train", ids, "bicycle", LAYOUT, "cpu", replays)
    counts = np.bincount(table.column("replay").to_numpy())
    assert counts[0] == plain.num_rows and 0.8 * plain.num_rows < counts[1] <= plain.num_rows
    log_rows = table.filter(table.column("replay").to_numpy() == 0)
    assert log_rows.drop(["replay"]).equals(plain)  # the log's rows unchanged
    tok = lambda t: np.stack(t.column("tokens").to_numpy(zero_copy_only=False))  # noqa: E731
    rep = table.filter(table.column("replay").to_numpy() == 1)
    first = tok(rep)[:, LAYOUT.slices()["route"].start * 7 + 2]  # the first route token's y: off the log's
    assert np.abs(first - tok(plain)[: len(first), LAYOUT.slices()["route"].start * 7 + 2]).max() > 0.05
    again = tokenise_chunk(reader, "train", ids, "bicycle", LAYOUT, "cpu", replays)
    assert again.equals(table)
    other = tokenise_chunk(reader, "train", ids, "bicycle", LAYOUT, "cpu", replace(replays, seed=4))
    assert not other.equals(table)
    out = write_tokens(synth_store, "train", "bicycle", None, tmp_path / "tok", replays=replays)
    assert out["replays"]["count"] == 2 and out["total_rows"] == table.num_rows
    assert "replay" in pq.read_schema(tmp_path / "tok" / out["shards"][0]).names


def test_tokenise_cli_records_layout_and_replays(synth_store, tmp_path):
    """`ecd tokenise --layout path --replays.count 1 --replays.lead-max 5 --replays.stop-decel 4` writes path
    tokens with a replay column and records both in its manifest; a bad noise option is one line, exit 2."""
    import json

    from typer.testing import CliRunner

    from cli import app

    out = tmp_path / "tok"
    args = ["tokenise", "--store", str(synth_store), "--split", "train", "--dynamics", "bicycle", "--layout", "path",
            "--replays.count", "1", "--replays.lead-max", "5", "--replays.stop-decel", "4",
            "--out", str(out)]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["layout"]["route"] == "path"
    assert manifest["replays"] == {**Replays(count=1, lead_max=5, stop_decel=4.0).to_dict()}
    assert "replay" in pq.read_schema(out / manifest["shards"][0]).names
    bad = CliRunner().invoke(app, [*args[:-2], "--replays.rho", "1.5", "--out", str(tmp_path / "bad")])
    assert bad.exit_code == 2 and "--replays.rho" in bad.output and "Traceback" not in bad.output


def test_train_il_refuses_tokens_of_another_layout(synth_store, tmp_path):
    from typer.testing import CliRunner

    from cli import app

    tok = tmp_path / "tok"
    write_tokens(synth_store, "train", "bicycle", None, tok)  # the paper's layout
    res = CliRunner().invoke(app, ["train", "il", "--store", str(synth_store), "--tokens", str(tok), "--layout", "path",
                                   "--preset", "tiny", "--out", str(tmp_path / "run")])  # fmt: skip
    assert res.exit_code == 2 and "paper layout, not --layout path" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "run" / "checkpoint").exists()


@pytest.mark.slow
def test_driven_replays_are_the_drivers_states_labelled_by_the_tracker(synth_store, il_checkpoint, tmp_path):
    """DAgger rows (Replays.driven): without noise, replay count+1 is the driver's own closed-loop
    rollout (log agents), each state within max_error of the log labelled with the tracker's action
    there, rebuilt here step by step; the tracker's replays before it are unchanged; the plan
    records the driver's weights, and reads back as the options that made it."""
    from model.planner import LearnedPlanner
    from model.tokens import observe
    from pipeline.tokens.tokenise_config import plan_record_options

    reader = ScenarioStore(synth_store)
    ids = reader.ids("train")
    quiet = Replays(count=1, sigma_accel=0.0, sigma_curvature=0.0, stop_decel=4.0, max_error=1.5)
    dagger = replace(quiet, driven=1, driver=str(il_checkpoint))
    driver = LearnedPlanner.load(il_checkpoint)
    table = tokenise_chunk(reader, "train", ids, "bicycle", LAYOUT, "cpu", dagger, driver)
    k = table.column("replay").to_numpy()
    tracker_only = tokenise_chunk(reader, "train", ids, "bicycle", LAYOUT, "cpu", quiet)
    assert table.filter(k <= 1).equals(tracker_only)  # the tracker's replays as without the driver

    sc = reader.load("train", ids)
    sim = Simulator(sc, SimConfig(dynamics="bicycle", agents="log", end_on_arrival=False))
    _, ok = log_actions(sc.log, "bicycle")
    sdc_ok = ok[sim.bidx, sim.sdc]
    state, tokens, labels = sim.reset(), [], []
    for t in range(sim.config.first_step, sim.config.last_step):
        keep = sdc_ok[:, t] & (lateral_error(sim, state)[0].abs() <= quiet.max_error)
        obs = observe(sim, state, LAYOUT)
        tokens.append(obs.values[keep].reshape(int(keep.sum()), -1))
        labels.append(tracker_action(sim, state, "bicycle", TrackerGains(stop_decel=4.0))[keep])
        state, _ = sim.step(state, driver.act(sim, state))
    driven = table.filter(k == 2)
    got_tokens = np.stack(driven.column("tokens").to_numpy(zero_copy_only=False))
    got_labels = np.stack(driven.column("action").to_numpy(zero_copy_only=False))
    want_tokens, want_labels = torch.cat(tokens).numpy(), torch.cat(labels).numpy()
    assert got_tokens.shape[0] == want_tokens.shape[0] > 0
    # rows in (t, scenario) order in both
    np.testing.assert_allclose(got_labels, want_labels, atol=1e-5)
    np.testing.assert_allclose(got_tokens, want_tokens, atol=1e-4)
    assert driven.num_rows < table.filter(k == 1).num_rows  # rows beyond max_error dropped

    out = write_tokens(synth_store, "train", "bicycle", None, tmp_path / "tok", replays=dagger)
    assert out["replays"]["driven"] == 1 and len(out["replays"]["driver_sha256"]) == 64
    plan = json.loads((tmp_path / "tok" / "plan.json").read_text())  # what `ecd tokenise --config` reads back
    options = plan_record_options(plan, tmp_path / "tok" / "plan.json")
    assert Replays(**options["replays"]) == replace(dagger, driver=str(Path(il_checkpoint).resolve()))
    with pytest.raises(InputError, match="driver"):
        Replays(count=1, driven=1)
