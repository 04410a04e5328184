"""`ecd synth` follows the output-folder rule (pipeline/synthesize.py): a folder records its
configuration's fingerprint (DIR/synth.json); the same configuration again is current (or made
again), another is refused with one line, and so is a non-empty folder that is not synthetic data.
The embedded default data's folder stays ecd's own (regenerated when stale).

SUMO is replaced by a stand-in that writes the files synth() writes, so the rule is tested in
milliseconds; the last test checks a real (SUMO-made) folder."""

from __future__ import annotations

import json
import shutil

import pytest
from synthkit import small_synth_config
from typer.testing import CliRunner

from cli import app
from pipeline import synthesize
from pipeline.synth import default_data
from pipeline.synth import generate as synth_run
from pipeline.synth.generate import SynthConfig

runner = CliRunner()
SMALL = ["--train", "5", "--val", "2", "--seed", "3"]


def _fake_synth(cfg: SynthConfig, workers: int = 1, progress=None) -> dict:
    """What synth() leaves in cfg.out, without SUMO."""
    _fake_synth.calls.append(cfg)
    cfg.out.mkdir(parents=True, exist_ok=True)
    for split in ("train", "val"):
        (cfg.out / f"{split}.tfrecord").write_bytes(f"{split} records of seed {cfg.seed}".encode())
    split = {"runs": 1, "per_family": {"grid": 1}, "manoeuvres": {}, "dropped_overlap": 0, "dropped_offroad": 0,
             "drop_rate": 0.0}  # fmt: skip
    splits = {"train": {**split, "scenarios": cfg.train}, "val": {**split, "scenarios": cfg.val}}
    summary = {"fingerprint": synth_run.synth_fingerprint(cfg), "config": cfg.to_dict(), "splits": splits}
    (cfg.out / "summary.json").write_text(json.dumps(summary))
    return summary


@pytest.fixture(autouse=True)
def no_sumo(monkeypatch):
    _fake_synth.calls = []
    monkeypatch.setattr(synthesize, "synth", _fake_synth)
    monkeypatch.setattr(default_data, "synth", _fake_synth)
    monkeypatch.setattr(synthesize, "sumo_binary", lambda name: name)


def _synth(out, *args):
    return runner.invoke(app, ["synth", "--out", str(out), *args])


def _refused(res, out, needle):
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), res.output
    assert str(out) in lines[0] and needle in lines[0] and "choose another --out" in lines[0], lines[0]


def _contents(out):
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file() and not p.name.startswith(".")}


def test_the_same_configuration_is_current_another_is_refused(tmp_path):
    out = tmp_path / "data"
    res = _synth(out, *SMALL)
    assert res.exit_code == 0, res.output
    assert len(_fake_synth.calls) == 1 and json.loads((out / "synth.json").read_text())["config"]["seed"] == 3
    before = _contents(out)
    res = _synth(out, *SMALL)  # the same command: nothing to do
    assert res.exit_code == 0 and "current" in res.output and "nothing to do" in res.output, res.output
    assert len(_fake_synth.calls) == 1
    for other in (["--seed", "4"], ["--train", "6"], ["--families", "grid"]):
        res = _synth(out, *SMALL, *other)
        _refused(res, out, "made with different arguments")
    assert len(_fake_synth.calls) == 1 and _contents(out) == before  # nothing regenerated
    moved = tmp_path / "moved"
    shutil.copytree(out, moved)  # the fingerprint is not of the folder's path: a moved folder is still this data
    res = _synth(moved, *SMALL)
    assert res.exit_code == 0 and "nothing to do" in res.output and len(_fake_synth.calls) == 1, res.output
    _refused(_synth(moved, *SMALL, "--seed", "4"), moved, "made with different arguments")


def test_a_folder_that_is_not_synthetic_data_is_refused(tmp_path):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    _refused(_synth(foreign, *SMALL), foreign, "does not hold synthetic data")
    (foreign / "summary.json").write_text('{"something": "else"}')  # not a synth summary either
    _refused(_synth(foreign, *SMALL), foreign, "does not hold synthetic data")
    assert sorted(p.name for p in foreign.iterdir() if not p.name.startswith(".")) == ["notes.txt", "summary.json"]
    file = tmp_path / "file"
    file.write_text("x")
    _refused(_synth(file, *SMALL), file, "is a file; ecd synth writes a folder there")  # cli.check_out
    assert not _fake_synth.calls


def test_an_interrupted_synth_is_made_again_and_still_refuses_others(tmp_path):
    out = tmp_path / "data"
    cfg = SynthConfig(out=out, train=5, val=2, seed=3)
    synthesize.claim(cfg)  # claimed, then killed before summary.json: what a stopped `ecd synth` leaves
    (out / "train.tfrecord").write_bytes(b"half")
    _refused(_synth(out, *SMALL, "--seed", "4"), out, "made with different arguments")
    res = _synth(out, *SMALL)
    assert res.exit_code == 0, res.output
    assert len(_fake_synth.calls) == 1 and (out / "train.tfrecord").read_bytes() == b"train records of seed 3"


def test_a_folder_made_before_the_marker_is_recognised_by_its_summary(tmp_path):
    out = tmp_path / "data"
    _fake_synth(SynthConfig(out=out, train=5, val=2, seed=3))  # synth() alone: summary.json, no synth.json
    _refused(_synth(out, *SMALL, "--seed", "4"), out, "made with different arguments")
    res = _synth(out, *SMALL)
    assert res.exit_code == 0 and "nothing to do" in res.output, res.output
    assert len(_fake_synth.calls) == 1 and (out / "synth.json").is_file()


def test_the_default_data_folder_is_regenerated_by_ecd_when_stale(tmp_path, monkeypatch):
    data = tmp_path / "default"
    monkeypatch.setattr(default_data, "DEFAULT_COUNTS", {"train": 16, "val": 8})
    default_data.ensure_default_data(data)
    assert _synth(data, "--train", "16", "--val", "8", "--seed", "0").exit_code == 0  # `ecd synth` claims it
    monkeypatch.setattr(default_data, "DEFAULT_COUNTS", {"train": 20, "val": 10})  # a newer ecd's default data
    default_data.ensure_default_data(data)  # ecd's own folder: regenerated, no refusal
    assert len(_fake_synth.calls) == 2 and json.loads((data / "summary.json").read_text())["config"]["train"] == 20
    res = _synth(data, "--train", "20", "--val", "10", "--seed", "0")  # the marker follows what the folder holds
    assert res.exit_code == 0 and "nothing to do" in res.output, res.output
    _refused(_synth(data, "--train", "16", "--val", "8", "--seed", "0"), data, "made with different arguments")


@pytest.mark.slow
def test_a_real_synth_folder_is_not_regenerated_by_other_arguments(synth_dir, tmp_path, monkeypatch):
    monkeypatch.undo()  # the real synth(); it must not run
    out = tmp_path / "data"
    shutil.copytree(synth_dir, out)
    before = _contents(out)
    # tests/synthkit.py's windows are not the CLI's: the same counts and seed are another configuration
    _refused(_synth(out, *SMALL), out, "made with different arguments")
    marker = json.loads((out / "synth.json").read_text())  # the folder's own configuration, from its summary
    assert marker["config"]["windows"]["windows_per_run"] == 1 and "out" not in marker["config"]
    assert {k: v for k, v in _contents(out).items() if k != "synth.json"} == before
    assert synthesize.claim(small_synth_config(out))  # its own configuration: held (and current)
    assert synthesize.is_current(small_synth_config(out))  # made in synth_dir, found current here
