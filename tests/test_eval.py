"""`ecd eval`, `ecd report`, `ecd render episodes`: outputs, statistics, pairing, resume, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from cli import app
from pipeline.episodes.tables import estimate
from pipeline.store.loader import ScenarioStore
from pipeline.util.stats import class_mean_interval, mean_interval, paired_difference, wilson
from sim.closed_loop import rollout
from sim.config import SimConfig
from sim.env import Simulator
from sim.idm import find_leads
from sim.planners import IdmPlanner, make_planner
from sim.protocol import Metric

runner = CliRunner()


def _eval(store, out, *args):
    res = runner.invoke(app, ["eval", "--store", str(store), "--out", str(out), "--device", "cpu", *args])
    assert res.exit_code == 0, res.output
    return res


def test_wilson_and_intervals_against_hand_values():
    # 0 of 80: upper bound z²/(n + z²); 40 of 80: centre 0.5, half-width z·sqrt(1/4/80 + z²/(4·80²))/(1 + z²/80).
    z = 1.959963984540054
    e = wilson(0, 80)
    assert e.low == 0 and e.high == pytest.approx(z * z / (80 + z * z))
    e = wilson(40, 80)
    half = z * math.sqrt(0.25 / 80 + z * z / (4 * 80 * 80)) / (1 + z * z / 80)
    assert (e.low, e.high) == pytest.approx((0.5 - half, 0.5 + half))
    m = mean_interval(np.array([0.2, 0.4, 0.6]))
    assert m.value == pytest.approx(0.4) and m.high - m.value == pytest.approx(z * 0.2 / math.sqrt(3))
    d = paired_difference(np.array([1, 1, 0, 1]), np.array([0, 1, 0, 0]))
    assert d.diff == pytest.approx(0.5) and d.significant == (d.low > 0)
    assert not paired_difference(np.ones(5), np.ones(5)).significant
    # AR[95:75]: the mean of per-episode scores in [0, 1] gets the Wilson interval at that mean,
    # which does not collapse at 100 % (the normal one would be [100, 100]).
    scores = np.array([1.0, 0.8, 0.6, 0.2, 0.4])
    full = estimate(Metric("AR[95:75]", "ar_mean", "score"), scores)
    assert (full.low, full.high) == pytest.approx((100 * wilson(3, 5).low, 100 * wilson(3, 5).high))
    top = estimate(Metric("AR[95:75]", "ar_mean", "score"), np.ones(80))
    assert top.value == 100 and top.low == pytest.approx(100 * wilson(80, 80).low) and top.low < 100
    # the mean over classes: the mean of the class means, SE from the per-class variances
    c = class_mean_interval(np.array([1.0, 0.0, 1.0, 1.0]), np.array(["a", "a", "b", "b"]))
    se = math.sqrt(0.5 / 2 + 0.0 / 2) / 2  # class a: var 0.5 over 2, class b: 0
    assert c.value == pytest.approx(0.75) and c.value - c.low == pytest.approx(z * se) and c.high == 1.0


def test_eval_outputs_and_summary_match_the_episodes(synth_store, tmp_path):
    out = tmp_path / "ev"
    res = _eval(synth_store, out, "--split", "train", "--planners", "expert,constant-velocity,idm")
    assert "| expert | delta | log | none |" in res.output
    for name in ("episodes.parquet", "summary.md", "summary.csv", "summary.json", "config.json"):
        assert (out / name).is_file()
    config = json.loads((out / "config.json").read_text())
    assert len(config["store_manifest_sha256"]) == 64 and config["scenarios"] == 5
    episodes = pl.read_parquet(out / "episodes.parquet")
    assert episodes.height == 15 and set(episodes["planner"]) == {"expert", "constant-velocity", "idm"}
    rows = json.loads((out / "summary.json").read_text())["runs"]
    thresholds = ["ar75", "ar80", "ar85", "ar90", "ar95"]
    for row in rows:
        ep = episodes.filter(pl.col("planner") == row["planner"])
        mean_ar = np.mean([ep[c].cast(float).mean() for c in thresholds])  # the mean of the five rates
        assert row["AR[95:75]"] == pytest.approx(100 * mean_ar, abs=1e-3)
        assert row["AR90"] == pytest.approx(100 * ep["ar90"].cast(float).mean(), abs=1e-3)
        assert row["CR"] == pytest.approx(100 * ep["collision"].cast(float).mean(), abs=1e-3)
        assert row["PR"] == pytest.approx(100 * ep["log_progress"].mean(), abs=1e-3)
    expert = next(r for r in rows if r["planner"] == "expert")
    assert expert["AR[95:75]"] == 100 and expert["OR"] == 0 and expert["CR"] == 0 and expert["PR"] == 100
    # The episode flags are the simulator's, scenario by scenario (full-length episodes).
    store = ScenarioStore(synth_store)
    sc = store.load("train", store.ids("train"))
    sim_cfg = SimConfig(dynamics="bicycle", end_on_arrival=False)
    final = rollout(Simulator(sc, sim_cfg), make_planner("constant-velocity")).final
    cv = episodes.filter(pl.col("planner") == "constant-velocity")
    order = {sid: i for i, sid in enumerate(sc.scenario_id)}
    cv = cv.sort(pl.col("scenario_id").replace_strict(order))
    assert cv["collision"].to_list() == final.collision.tolist() and cv["steps"].to_list() == final.steps.tolist()


def test_shifts_are_identical_across_planners(synth_store, tmp_path):
    out = tmp_path / "ev"
    _eval(synth_store, out, "--split", "train", "--planners", "expert,constant-velocity,idm", "--shift", "both",
          "--max-xy", "2", "--max-yaw-deg", "8", "--seed", "3")  # fmt: skip
    ep = pl.read_parquet(out / "episodes.parquet")
    cols = ["scenario_id", "shift_dx", "shift_dy", "shift_dyaw"]
    shifts = {p: ep.filter(pl.col("planner") == p).select(cols).sort("scenario_id") for p in ep["planner"].unique()}
    first = shifts.pop("expert")
    xyz = first.select(cols[1:]).to_numpy()
    assert (np.abs(xyz).sum(1) > 0).any()
    assert (np.abs(xyz) <= np.array([2.0, 2.0, math.radians(8) + 1e-6])).all()
    for other in shifts.values():
        assert other.equals(first)


def test_sweep_resumes_and_refuses_other_arguments(synth_store, tmp_path):
    out = tmp_path / "sweep"
    args = [
        "--split",
        "val",
        "--planners",
        "expert,constant-velocity",
        "--sweep",
        "--sweep-xy",
        "0,2",
        "--sweep-yaw",
        "0,8",
    ]
    _eval(synth_store, out, *args)
    runs = sorted((out / "runs").iterdir())
    assert len(runs) == 2 * 4 and (out / "sweep.png").is_file() and (out / "sweep.svg").is_file()
    before = (out / "episodes.parquet").read_bytes()
    stamps = {r.name: (r / "episodes.parquet").stat().st_mtime_ns for r in runs}
    (runs[3] / "summary.json").unlink()  # as if interrupted while writing this run
    _eval(synth_store, out, *args)
    after = {r.name: (r / "episodes.parquet").stat().st_mtime_ns for r in runs}
    changed = [k for k in stamps if stamps[k] != after[k]]
    assert changed == [runs[3].name]
    assert pq.read_table(out / "episodes.parquet").equals(pq.read_table(pa.BufferReader(before)))
    res = runner.invoke(app, ["eval", "--store", str(synth_store), "--out", str(out), "--split", "val"])
    assert res.exit_code == 2 and "different arguments" in res.output


def test_report_pairs_runs(synth_store, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    _eval(synth_store, a, "--split", "train", "--planners", "expert")
    _eval(synth_store, b, "--split", "train", "--planners", "constant-velocity")
    res = runner.invoke(app, ["report", str(a), str(b), "--out", str(tmp_path / "rep")])
    assert res.exit_code == 0, res.output
    ea = pl.read_parquet(a / "episodes.parquet").sort("scenario_id")
    eb = pl.read_parquet(b / "episodes.parquet").sort("scenario_id")
    want = 100 * (eb["ar_mean"] - ea["ar_mean"]).mean()  # ΔAR[95:75]: the mean per-episode difference
    cv_row = next(line for line in res.output.splitlines() if line.startswith("| constant-velocity"))
    assert f"{want:+.2f}" in cv_row.split("|")[13]
    assert (tmp_path / "rep.md").is_file() and (tmp_path / "rep.csv").is_file()
    # Runs whose shifts differ cannot be paired.
    c = tmp_path / "c"
    _eval(synth_store, c, "--split", "train", "--planners", "constant-velocity")
    table = pl.read_parquet(c / "episodes.parquet").with_columns(pl.lit(0.5).alias("shift_dx"))
    table.write_parquet(c / "episodes.parquet")
    res = runner.invoke(app, ["report", str(a), str(c)])
    assert res.exit_code == 2 and "different shifts" in res.output
    res = runner.invoke(app, ["report", str(a), "--baseline", "nobody"])
    assert res.exit_code == 2 and "matches no run" in res.output


def test_render_episodes_of_a_run(synth_store, tmp_path):
    out = tmp_path / "ev"
    _eval(synth_store, out, "--split", "train", "--planners", "constant-velocity")
    failed = pl.read_parquet(out / "episodes.parquet")
    n_failed = int((failed["collision"] | failed["offroad"]).sum())
    res = runner.invoke(
        app, ["render", "episodes", str(out), "--failed", "--out", str(tmp_path / "r"), "--format", "png"]
    )
    assert res.exit_code == 0, res.output
    assert len(list((tmp_path / "r").glob("*.png"))) == n_failed > 0
    res = runner.invoke(app, ["render", "episodes", str(tmp_path), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "not an ecd eval output" in res.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--split", "test"], "no split 'test'"),
        (["--planners", "oracle"], "unknown planner"),
        (["--shift", "sideways"], "Invalid value for '--shift'"),
        (["--shift", "axis", "--max-xy", "50"], "outside"),
        (["--shift", "yaw", "--max-yaw-deg", "120"], "outside"),
        (["--agents", "polite"], "Invalid value for '--agents'"),
        (["--dynamics", "waypoints"], "Invalid value for '--dynamics'"),
        (["--sweep", "--sweep-xy", "1,x"], "--sweep-xy"),
        (["--sweep", "--sweep-yaw", "0,200"], "outside"),
    ],
)
def test_bad_input_is_one_line(synth_store, tmp_path, args, message):
    res = runner.invoke(app, ["eval", "--store", str(synth_store), "--out", str(tmp_path / "x"), *args])
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "x" / "episodes.parquet").exists()


def test_missing_store_is_one_line(tmp_path):
    res = runner.invoke(app, ["eval", "--store", str(tmp_path / "nope"), "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "Traceback" not in res.output


@pytest.mark.slow  # seconds: left out of the quick tier
def test_real_sample_rows_in_both_agent_settings(womd_store, tmp_path):
    for agents in ("log", "reactive"):
        out = tmp_path / agents
        _eval(womd_store, out, "--planners", "expert,constant-velocity", "--agents", agents)
        ep = pl.read_parquet(out / "episodes.parquet")
        assert ep.height == 2 and set(ep["agents"]) == {agents}
        expert = ep.filter(pl.col("planner") == "expert").row(0, named=True)
        if agents == "log":
            assert expert["arrived"] and not expert["collision"] and not expert["offroad"]


def test_idm_planner_follows_the_route_without_a_lead(synth_store):
    store = ScenarioStore(synth_store)
    sc = store.load("train", store.ids("train"))
    sim = Simulator(sc, SimConfig(dynamics="delta", end_on_arrival=False))
    state = sim.reset()
    nxt, _ = sim.step(state, IdmPlanner("delta", stop_at_end=False).act(sim, state))
    # Without a lead (and without the stop line at the route's end, tests/test_protocol.py), delta
    # dynamics put the SDC on its route where the free-road IDM law takes it.
    has, _, _ = find_leads(
        state.xyz[..., :2], state.yaw, state.vel, sim.length, sim.width, state.valid, sim.sdc_onehot, 10.0
    )
    free = ~has[sim.bidx, sim.sdc]
    v = sim.sdc_state(state).speed
    v_new = torch.clamp(v + 2.0 * (1 - (v / 30.0) ** 4) * 0.1, min=0.0)
    want = torch.minimum(state.route_s + 0.5 * (v + v_new) * 0.1, sim.route.length)
    assert free.sum() >= 3
    assert torch.allclose(nxt.route_s[free], want[free], atol=2e-3)
