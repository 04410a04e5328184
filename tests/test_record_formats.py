"""The record-format registry (pipeline/womd/record_formats.py): a third format joins by one module.

The toy format here is a tf.Example behind a 4-byte magic and zlib: registered in this module
alone, `ecd ingest` reads a file of it into the same store rows as the plain tf.Examples, counts
it in the split's dataset record, and without it the records are refused as bad tf.Examples."""

from __future__ import annotations

import json
import zlib

import pytest
from procedural import write_scenarios
from typer.testing import CliRunner

from cli import app
from pipeline.store.loader import ScenarioStore
from pipeline.womd.features import decode_scenario
from pipeline.womd.record_formats import FORMATS, RecordFormat, decode_record, formats, register
from pipeline.womd.tfrecord import TFRecordWriter, iter_records

MAGIC = b"TOY1"
TOY = RecordFormat("toy", lambda data: data[:4] == MAGIC,
                   lambda data, fid: decode_scenario(zlib.decompress(data[4:]), fid))  # fmt: skip

runner = CliRunner()


@pytest.fixture
def toy_format():
    register(TOY)
    yield TOY
    del FORMATS[TOY.name]


def _files(tmp_path):
    plain = write_scenarios(tmp_path / "plain.tfrecord", 3, seed=5, prefix="toy")
    toy = tmp_path / "toy.tfrecord"
    with TFRecordWriter(toy) as w:
        for _, data in iter_records(plain):
            w.write(MAGIC + zlib.compress(data))
    return plain, toy


def _ingest(path, store):
    return runner.invoke(app, ["ingest", str(path), "--out", str(store), "--split", "train"])


def test_a_registered_format_is_ingested_as_its_scenarios_and_counted(toy_format, tmp_path):
    plain, toy = _files(tmp_path)
    assert [f.name for f in formats()][-1] == "tf_example"  # the fallback is tried last
    for path, store in ((plain, tmp_path / "a"), (toy, tmp_path / "b")):
        res = _ingest(path, store)
        assert res.exit_code == 0, res.output
    a, b = ScenarioStore(tmp_path / "a"), ScenarioStore(tmp_path / "b")
    ids = a.ids("train")
    assert ids == b.ids("train") and len(ids) == 3
    ta, tb = (s.table("train", ids) for s in (a, b))
    differ = [c for c in ta.column_names if not ta.column(c).equals(tb.column(c))]
    assert differ in ([], ["source_file"]), differ  # where each row came from may differ, nothing else
    manifest = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert manifest["splits"]["train"]["dataset"]["formats"] == {"toy": 3}


def test_without_the_format_its_records_are_bad_tf_examples(tmp_path):
    _, toy = _files(tmp_path)
    assert "toy" not in {f.name for f in formats()}
    res = _ingest(toy, tmp_path / "store")
    assert res.exit_code == 2 and "record 0" in res.output and "Traceback" not in res.output, res.output
    with pytest.raises(ValueError, match="registered twice"):
        register(RecordFormat("scenario", lambda data: False, TOY.decode))


def test_decode_record_tells_the_built_in_formats_apart(tmp_path):
    plain, _ = _files(tmp_path)
    _, data = next(iter_records(plain))
    scenario, name = decode_record(data, "fallback", None)
    assert name == "tf_example" and scenario.scenario_id.startswith("toy")
