"""`ecd migrate` (pipeline/workflows/migrate.py): the readers refuse the older record formats naming
it; it rewrites checkpoints and evaluations to the current ones, after which they load and
re-simulate as before; migrating twice changes nothing. (Quickstarts: tests/test_calibrate.py.)"""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cli import app
from model.checkpoint import read_config
from pipeline.episodes.resimulate import read_run, resimulate
from sim.errors import UserError

runner = CliRunner()


def test_a_checkpoint_of_format_one_is_refused_then_migrated(il_checkpoint, tmp_path):
    import shutil

    ck = tmp_path / "checkpoint"
    shutil.copytree(il_checkpoint, ck)
    record = json.loads((ck / "config.json").read_text())
    record["action_space"] = {"bicycle": "bicycle", "delta": "waypoints"}[record.pop("dynamics")]
    (ck / "config.json").write_text(json.dumps(record))
    with pytest.raises(UserError, match=f"run `ecd migrate {ck}` first"):
        read_config(ck)
    dry = runner.invoke(app, ["migrate", str(tmp_path), "--dry-run"])
    assert dry.exit_code == 0 and "would change 1" in dry.output and "action_space" in (ck / "config.json").read_text()
    res = runner.invoke(app, ["migrate", str(tmp_path)])
    assert res.exit_code == 0 and "action_space bicycle -> dynamics bicycle" in res.output, res.output
    assert read_config(ck)["dynamics"] == "bicycle" == read_config(il_checkpoint)["dynamics"]
    assert runner.invoke(app, ["migrate", str(tmp_path)]).output.startswith("nothing to migrate")


@pytest.mark.slow
def test_an_evaluation_of_before_issue_16_is_refused_then_migrated_and_re_simulates(procedural_store, tmp_path):
    """An evaluation as ecd wrote it before issues 11 and 16: ecd's old IDM, episodes ending at
    arrival, no planner_spec column. Made here by running today's eval with end-at-arrival and log
    agents (the IDM then drives no object) and deleting the records an old one lacks."""
    out = tmp_path / "eval"
    res = runner.invoke(app, ["eval", "--store", str(procedural_store), "--planners", "expert,constant-velocity",
                              "--protocol", "end-at-arrival", "--device", "cpu", "--out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.output
    config = json.loads((out / "config.json").read_text())
    del config["idm"], config["protocol"]
    (out / "config.json").write_text(json.dumps(config))
    tables = [out / "episodes.parquet", *sorted((out / "runs").glob("*/episodes.parquet"))]
    for t in tables:
        pq.write_table(pq.read_table(t).drop_columns(["planner_spec"]), t)
    refused = runner.invoke(app, ["render", "episodes", str(out), "--limit", "1", "--out", str(tmp_path / "r")])
    assert refused.exit_code == 2 and f"run `ecd migrate {out}` first" in refused.output, refused.output
    again = runner.invoke(app, ["eval", "--config", str(out / "config.json"), "--out", str(tmp_path / "again")])
    assert again.exit_code == 2 and f"run `ecd migrate {out}` first" in again.output, again.output
    res = runner.invoke(app, ["migrate", str(out)])
    assert res.exit_code == 0 and f"migrated {2 + len(tables)} record(s)" in res.output, res.output
    migrated, rows = read_run(out)
    assert migrated["protocol"] == "end-at-arrival" and migrated["idm"]["path_end"] == "stop"
    assert {r["planner_spec"] for r in rows} == {"expert", "constant-velocity"}
    replayed = list(resimulate(out, migrated, rows[:4]))  # raises unless every episode is reproduced
    assert sum(len(r.members) for r in replayed) == 4
    assert runner.invoke(app, ["migrate", str(out)]).output.startswith("nothing to migrate")
