"""The CLI as a user runs it: default data, GZIP input, workers, inspect, docs queries."""

from __future__ import annotations

import gzip
import re
from pathlib import Path

import polars as pl
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cli import app
from pipeline.store.loader import ScenarioStore

runner = CliRunner()
DOCS = Path(__file__).resolve().parents[1] / "docs" / "store.md"


@pytest.fixture(scope="module")
def default_store(tmp_path_factory) -> Path:
    """`ecd ingest` with no source, as the README's main command runs it (scratch directory, and
    one network run per split instead of the default's ten and five, to stay fast)."""
    work = tmp_path_factory.mktemp("work")
    data = work / "data" / "default"
    store = work / "store"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("pipeline.synth.default_data.DEFAULT_COUNTS", {"train": 16, "val": 8})
        res = runner.invoke(app, ["ingest", "--out", str(store), "--default-data", str(data)])
    assert res.exit_code == 0, res.output
    assert (data / "train.tfrecord").is_file() and (data / "val.tfrecord").is_file()
    return store


def test_default_ingest_writes_train_and_val(default_store):
    store = ScenarioStore(default_store)
    assert store.splits == ["train", "val"]
    assert len(store.ids("train")) == 16 and len(store.ids("val")) == 8
    assert not set(store.ids("train")) & set(store.ids("val"))


def test_inspect_reports_counts_and_types(default_store):
    res = runner.invoke(app, ["inspect", str(default_store)])
    assert res.exit_code == 0, res.output
    assert re.search(r"split=train: 16 scenarios in 1 shards", res.output)
    assert "per scenario (mean / min / median / max)" in res.output
    # Object counts by type, from the store's list columns (synthetic slots are filled by objects
    # that are valid in the window, so used slots = objects valid at some step).
    frame = pl.scan_parquet(str(default_store / "scenarios" / "split=train" / "*.parquet"))
    types = frame.select(pl.col("object_type").explode()).collect().to_series().to_list()
    expect = ", ".join(
        f"{name} {types.count(code)}" for code, name in ((1, "vehicle"), (2, "pedestrian"), (3, "cyclist"))
    )
    train_part = res.output.split("split=val")[0]
    assert f"objects valid at any step: {expect}, other 0" in train_part


@pytest.mark.slow  # seconds: left out of the quick tier
def test_gzip_input_gives_the_same_rows(tmp_path, procedural_file):
    gz = tmp_path / "proc.tfrecord.gz"
    gz.write_bytes(gzip.compress(procedural_file.read_bytes()))
    outs = {}
    for name, src in (("plain", procedural_file), ("gzip", gz)):
        outs[name] = tmp_path / name
        res = runner.invoke(app, ["ingest", str(src), "--out", str(outs[name]), "--workers", "2"])
        assert res.exit_code == 0, res.output
    a = pq.read_table(next((outs["plain"] / "scenarios" / "split=train").glob("*.parquet"))).drop(["source_file"])
    b = pq.read_table(next((outs["gzip"] / "scenarios" / "split=train").glob("*.parquet"))).drop(["source_file"])
    assert a.equals(b)


def _doc_queries() -> list[str]:
    text = DOCS.read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_docs_polars_queries_run(default_store):
    blocks = _doc_queries()
    assert len(blocks) >= 3
    for code in blocks:
        scope = {"STORE": str(default_store)}
        exec(code, scope)  # the documented queries must work on a real store
        assert "result" in scope, code
        assert scope["result"] is not None
