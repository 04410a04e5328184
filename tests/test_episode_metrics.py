"""The episode-metric registry (sim/protocol.py): a new metric joins by one module.

The toy metric here, SR (the SDC stood still at some step while its log drove), is declared in
this module alone; the simulator keeps its accumulator, episodes get its column, and `ecd eval`'s
summary lists it after the built-in metrics. Without it, the built-in columns and tables are as
before."""

from __future__ import annotations

import json

import polars as pl
import pytest
import torch
from simkit import constant_speed_track, edge_line, make_scenario
from typer.testing import CliRunner

from cli import app
from sim.closed_loop import episode_flags
from sim.config import SimConfig
from sim.env import Simulator
from sim.protocol import EpisodeMetric, Fold, Metric, metrics, register_metric, unregister_metric

STANDSTILL = EpisodeMetric(
    Metric("SR", "standstill", "rate"), lambda f: (f.speed < 0.5) & (f.log_speed > 2.0) & f.log_ok, Fold.ANY
)  # fmt: skip
SLOWEST = EpisodeMetric(Metric("vmin", "min_speed_gap", "mean"), lambda f: f.log_speed - f.speed, Fold.MAX)


@pytest.fixture
def toy_metrics():
    for m in (STANDSTILL, SLOWEST):
        register_metric(m)
    yield
    for m in (STANDSTILL, SLOWEST):
        unregister_metric(m.metric.column)


def _lane():
    edges = [edge_line(-20, 150, -5.0, True), edge_line(-20, 150, 5.0, False)]
    return make_scenario([constant_speed_track(0.0, 0.0, 0.0, 10.0)], [(4.5, 2.0)], edges=edges)


def test_the_simulator_folds_a_registered_metric_into_its_episode_column(toy_metrics):
    """Braking to a stop while the log drives on at 10 m/s: SR true from the step the SDC stands,
    the largest speed gap the log's 10 m/s; both as a loop over the states says."""
    sim = Simulator(_lane(), SimConfig(end_on_arrival=False))
    state, stood, gap = sim.reset(), False, 0.0
    for accel in [-6.0] * 16 + [-4.0, 0.0, 0.0]:
        state, _ = sim.step(state, torch.tensor([[accel, 0.0]]))
        speed = float(state.vel[0, 0].norm())
        stood = stood or speed < 0.5
        gap = max(gap, 10.0 - speed)
    flags = episode_flags(state)
    assert bool(flags["standstill"][0]) is stood is True
    assert float(flags["min_speed_gap"][0]) == pytest.approx(gap, abs=1e-4)
    cruising = Simulator(_lane(), SimConfig(end_on_arrival=False))
    state = cruising.reset()
    state, _ = cruising.step(state, torch.tensor([[0.0, 0.0]]))
    assert not bool(episode_flags(state)["standstill"][0])


def test_ecd_eval_reports_a_registered_metric(toy_metrics, procedural_store, tmp_path):
    out = tmp_path / "eval"
    res = CliRunner().invoke(app, ["eval", "--store", str(procedural_store), "--planners", "expert,idm",
                                   "--device", "cpu", "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    episodes = pl.read_parquet(out / "episodes.parquet")
    assert {"standstill", "min_speed_gap"} <= set(episodes.columns)
    assert not episodes.filter(pl.col("planner") == "expert")["standstill"].any()  # the log itself never stands
    summary = json.loads((out / "summary.json").read_text())
    for row in summary["runs"]:
        mine = episodes.filter(pl.col("planner") == row["planner"])
        assert row["SR"] == pytest.approx(100 * mine["standstill"].mean(), abs=1e-3)  # summaries keep 4 digits
    assert [m.name for m in metrics("full-episode")][-2:] == ["SR", "vmin"]
    assert "SR" in res.output


def test_without_registered_metrics_the_tables_are_the_built_in_ones():
    assert [m.name for m in metrics("full-episode")] == ["AR[95:75]", "AR90", "OR", "CR", "PR"]
    sim = Simulator(_lane(), SimConfig())
    assert sim.reset().metric_acc.shape == (1, 0) and "standstill" not in episode_flags(sim.reset())
    with pytest.raises(ValueError, match="registered twice"):
        register_metric(EpisodeMetric(Metric("OR2", "offroad", "rate"), lambda f: f.offroad, Fold.ANY))
