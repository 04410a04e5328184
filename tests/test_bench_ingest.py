"""`ecd bench ingest --format scenario`: wire-level copies of the real Scenario-proto sample."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import app
from pipeline.bench.ingest_bench import replicate, run_bench, scenario_id_template, with_scenario_id
from pipeline.util.input_error import InputError
from pipeline.womd.example_proto import _len_field
from pipeline.womd.scenario_proto import decode_scenario_proto
from pipeline.womd.tfrecord import iter_records


def _same(a, b) -> bool:
    """Two WomdScenarios equal in every array (bit for bit) and field."""
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, dict):
            if x.keys() != y.keys() or not all(np.array_equal(x[k], y[k]) for k in x):
                return False
        elif isinstance(x, np.ndarray):
            if not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


def test_scenario_copies_differ_only_in_their_id(womd_scenario_sample, tmp_path):
    out = replicate(womd_scenario_sample, 3, tmp_path / "copies.tfrecord", record_format="scenario")
    (_, original), *_ = iter_records(womd_scenario_sample)
    base = decode_scenario_proto(original, "x")
    copies = [data for _, data in iter_records(out)]
    assert len(copies) == 3 and all(len(c) == len(original) + 6 for c in copies)  # "-0000k" in the id
    for k, data in enumerate(copies):
        copy = decode_scenario_proto(data, "x")
        assert copy.scenario_id == f"{base.scenario_id}-{k:05d}"
        assert _same(dataclasses.replace(copy, scenario_id=base.scenario_id), base)
    # a record without a scenario_id gets one, at the end; several: written once, where the first was
    head, tail, sid = scenario_id_template(b"\x30\x01", "fallback")
    assert (head, tail, sid) == (b"\x30\x01", b"", "fallback")
    record = _len_field(5, b"a") + b"\x30\x01" + _len_field(5, b"b")
    head, tail, sid = scenario_id_template(record, "fallback")
    assert sid == "b" and with_scenario_id(head, tail, "c") == _len_field(5, b"c") + b"\x30\x01"


def test_formats_are_checked(womd_scenario_sample, womd_sample, tmp_path):
    with pytest.raises(InputError, match="not a Scenario proto"):
        replicate(womd_sample, 2, tmp_path / "a.tfrecord", record_format="scenario")
    with pytest.raises(InputError, match="is a Scenario proto"):
        replicate(womd_scenario_sample, 2, tmp_path / "b.tfrecord")


def test_run_bench_on_scenario_copies(womd_scenario_sample):
    text = run_bench(womd_scenario_sample, 4, [1], 4, "cpu", passes=1, record_format="scenario")
    assert "4 copies of motion_data_one_scenario.tfrecord (ids changed, poses not" in text
    assert "| ingest | scenario | 1 | 4 |" in text


def test_cli_format_option_and_its_default_source(womd_scenario_sample, monkeypatch):
    monkeypatch.chdir(Path(__file__).resolve().parents[1])  # the default sources are relative to the repository
    res = CliRunner().invoke(app, ["bench", "ingest", "--format", "scenario", "--records", "2", "--workers", "1",
                                   "--device", "cpu"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "2 copies of motion_data_one_scenario.tfrecord" in res.output and "| ingest | scenario |" in res.output
    res = CliRunner().invoke(app, ["bench", "ingest", "--format", "proto"])
    assert res.exit_code == 2 and "tf_example" in res.output
