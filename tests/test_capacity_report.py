"""`ecd report` refuses runs on stores of different roadgraph capacity (the real Scenario-proto sample)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def stores(womd_scenario_sample, tmp_path_factory):
    """The Scenario sample ingested as split val at 20,000 and 30,000 roadgraph points."""
    root = tmp_path_factory.mktemp("capacity")
    out = {}
    for points in (20_000, 30_000):
        store = root / f"store-{points}"
        res = runner.invoke(app, ["ingest", str(womd_scenario_sample), "--out", str(store), "--split", "val",
                                  "--roadgraph-points", str(points)])  # fmt: skip
        assert res.exit_code == 0, res.output
        out[points] = store
    return out


def _eval(store, out, *args):
    res = runner.invoke(app, ["eval", "--store", str(store), "--planners", "expert", "--out", str(out),
                              "--device", "cpu", *args])  # fmt: skip
    assert res.exit_code == 0, res.output
    return out


@pytest.mark.slow  # seconds: left out of the quick tier
def test_report_refuses_runs_of_different_capacity(stores, tmp_path):
    a, b = _eval(stores[20_000], tmp_path / "a"), _eval(stores[30_000], tmp_path / "b")
    assert json.loads((a / "config.json").read_text())["store_dataset"]["capacity"] == 20_000
    res = runner.invoke(app, ["report", str(a), str(b)])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.output
    assert str(a) in lines[0] and str(b) in lines[0]
    assert "v1.0-v1.1 (20000 points) vs v1.2+ (30000 points)" in lines[0]
    # a capacity that varies per scenario (null) is not a known one either
    config = json.loads((b / "config.json").read_text())
    config["store_dataset"]["capacity"] = None
    (b / "config.json").write_text(json.dumps(config))
    res = runner.invoke(app, ["report", str(a), str(b)])
    assert res.exit_code == 2 and "varying roadgraph points" in res.output and "20000 points" in res.output


@pytest.mark.slow  # seconds: left out of the quick tier
def test_report_pairs_runs_of_one_capacity(stores, tmp_path):
    a = _eval(stores[30_000], tmp_path / "a")
    b = _eval(stores[30_000], tmp_path / "b", "--dynamics", "bicycle")
    res = runner.invoke(app, ["report", str(a), str(b)])
    assert res.exit_code == 0, res.output
    assert "| expert | bicycle |" in res.output


@pytest.mark.slow  # seconds: left out of the quick tier
def test_runs_without_the_record_compare_only_with_each_other(stores, tmp_path):
    a, b = _eval(stores[20_000], tmp_path / "a"), _eval(stores[20_000], tmp_path / "b", "--dynamics", "bicycle")
    before = (a / "config.json").read_text()
    for run in (a, b):  # as written before ecd recorded the store's dataset
        config = json.loads((run / "config.json").read_text())
        del config["store_dataset"]
        (run / "config.json").write_text(json.dumps(config))
    assert runner.invoke(app, ["report", str(a), str(b)]).exit_code == 0
    c = _eval(stores[20_000], tmp_path / "c", "--dynamics", "bicycle")
    res = runner.invoke(app, ["report", str(a), str(c)])
    assert res.exit_code == 2 and "unknown capacity" in res.output and str(a) in res.output
    # the same eval into the old directory resumes (the record is not fingerprinted) and records it
    _eval(stores[20_000], a)
    assert (a / "config.json").read_text() == before
    assert runner.invoke(app, ["report", str(a), str(c)]).exit_code == 0
