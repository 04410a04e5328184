"""`ecd eval --reward FORM`: the episodes' return under a PPO reward form, with its training episode
ends (the E1 question of issue 28: which driving does the trained reward prefer?)."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from cli import app

runner = CliRunner()


@pytest.mark.slow  # seconds: left out of the quick tier
def test_eval_reward_is_the_forms_return_with_its_episode_ends(procedural_store, tmp_path):
    tables = {}
    for form in ("bounded", "authors", "carl"):
        out = tmp_path / form
        res = runner.invoke(app, ["eval", "--store", str(procedural_store), "--planners", "constant-velocity",
                                  "--reward", form, "--device", "cpu", "--out", str(out)])  # fmt: skip
        assert res.exit_code == 0, res.output
        assert json.loads((out / "config.json").read_text())["reward"] == form
        tables[form] = pl.read_parquet(out / "episodes.parquet")
    b = {k: tables["bounded"][k].to_numpy() for k in ("offroad", "collision", "first_offroad", "first_collision")}
    failed = b["offroad"] | b["collision"]
    assert failed.any() and not failed.all()  # both kinds of episode, so the checks below bite
    first = np.minimum(np.where(b["first_offroad"] < 0, 10**6, b["first_offroad"]),
                       np.where(b["first_collision"] < 0, 10**6, b["first_collision"]))  # fmt: skip
    for form in ("bounded", "carl"):  # a failure ends the episode at its step (episodes start at t = 10)
        np.testing.assert_array_equal(tables[form]["steps"].to_numpy()[failed], first[failed] - 10)
    assert (tables["authors"]["steps"] == 80).all() and (tables["authors"]["reward"] <= 1e-6).all()
    carl, clean = {k: tables["carl"][k].to_numpy() for k in ("reward", "log_progress_max")}, ~failed
    # carl pays route progress: a clean episode earns at most the progress it made, a failed one loses 1
    assert (carl["reward"][clean] <= carl["log_progress_max"][clean] + 1e-5).all()
    assert (carl["reward"][clean] >= 0).all() and (carl["reward"][failed] < 0).all()
    assert (tables["bounded"]["reward"].to_numpy()[clean] > 0).all()
