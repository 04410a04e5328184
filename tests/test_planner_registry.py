"""The reference-planner registry (sim/planners.py): a new planner joins by one module.

The toy planner here, `brake` (decelerate at 2 m/s² from the first step), is registered in this
module alone; `ecd eval --planners brake` runs it beside the built-in ones, and it makes less
progress than constant velocity on the same scenarios."""

from __future__ import annotations

import polars as pl
import pytest
import torch
from typer.testing import CliRunner

from cli import app
from sim.choices import Dynamics
from sim.errors import UserError
from sim.planners import REFERENCE_PLANNERS, make_planner, reference_planner


class BrakePlanner:
    def __init__(self, dynamics: Dynamics = Dynamics.BICYCLE) -> None:
        if dynamics is not Dynamics.BICYCLE:
            raise UserError("brake acts in the bicycle action space")
        self.name, self.dynamics = "brake", dynamics

    def act(self, sim, state) -> torch.Tensor:
        return torch.tensor([-2.0, 0.0], device=state.t.device).expand(state.t.shape[0], 2)


@pytest.fixture
def brake():
    reference_planner("brake", Dynamics.BICYCLE)(BrakePlanner)
    yield
    del REFERENCE_PLANNERS["brake"]


def test_a_registered_planner_is_evaluated_by_name(brake, procedural_store, tmp_path):
    out = tmp_path / "eval"
    res = CliRunner().invoke(app, ["eval", "--store", str(procedural_store), "--planners",
                                   "brake,constant-velocity", "--device", "cpu", "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    episodes = pl.read_parquet(out / "episodes.parquet")
    pr = {p: episodes.filter(pl.col("planner") == p)["log_progress"].mean() for p in ("brake", "constant-velocity")}
    assert pr["brake"] < pr["constant-velocity"]
    assert make_planner("brake").dynamics is Dynamics.BICYCLE


def test_an_unknown_planner_names_the_registered_ones(brake):
    with pytest.raises(UserError, match="expert, constant-velocity, idm, brake"):
        make_planner("nope")
    with pytest.raises(ValueError, match="registered twice"):
        reference_planner("expert", Dynamics.DELTA)(BrakePlanner)
