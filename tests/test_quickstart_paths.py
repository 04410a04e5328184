"""A quickstart folder re-renders from anywhere: the quickstart gives its stages absolute paths
(and records them in quickstart.json), and `ecd render episodes` finds the store and checkpoints
an eval recorded relative to its cwd, or at a place the folder has since moved from, relative to
the eval folder itself. A tiny folder (the procedural store, an untrained checkpoint, one eval
setting) stands in for a quickstart run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli import app
from pipeline.episodes.resimulate import locate
from pipeline.workflows import quickstart as qs_module
from pipeline.workflows.calibrate import Calibration
from pipeline.workflows.costs import CALIBRATION_REFERENCE
from pipeline.workflows.quickstart import Quickstart, QuickstartConfig
from sim.choices import Agents, ShiftMode

runner = CliRunner()


def _ok(args):
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return res


def _render(eval_dir: Path, out: Path) -> list[Path]:
    _ok(["render", "episodes", str(eval_dir), "--out", str(out), "--format", "png", "--limit", "2"])
    return sorted(out.glob("*.png"))


def _tree(root: Path, store: Path, checkpoint: Path) -> None:
    """What the quickstart's store and il-bicycle stages leave."""
    shutil.copytree(store, root / "store")
    shutil.copytree(checkpoint, root / "il-bicycle" / "checkpoint")


@pytest.fixture
def one_setting(monkeypatch):
    """The quickstart's eval with one setting (log replay) of two planners."""
    setting = (Agents.LOG, ShiftMode.NONE, 0.0, 0.0, ("idm", "il-bicycle"))
    monkeypatch.setattr(qs_module.Quickstart, "settings", lambda self: {"log": setting})


@pytest.mark.slow  # seconds: left out of the quick tier
def test_a_quickstart_eval_renders_from_another_cwd_and_after_a_move(
    procedural_store, il_checkpoint, tmp_path, monkeypatch, one_setting
):
    work, elsewhere = tmp_path / "work", tmp_path / "elsewhere"
    work.mkdir()
    elsewhere.mkdir()
    monkeypatch.chdir(work)
    qs = Quickstart(QuickstartConfig(Path("runs/quickstart"), budget_minutes=0.5), lambda line: None,
                    measure=lambda: Calibration("cpu", **CALIBRATION_REFERENCE, ppo_envs=64, seconds=15.0))  # fmt: skip
    assert qs.out == work / "runs" / "quickstart" and qs.store.is_absolute() and qs.subset.is_absolute()
    qs.claim()
    record = json.loads((qs.out / "quickstart.json").read_text())
    assert record["paths"]["store"] == str(work / "runs/quickstart/store")
    assert record["paths"]["checkpoints"]["il-bicycle"] == str(work / "runs/quickstart/il-bicycle/checkpoint")
    _tree(qs.out, procedural_store, il_checkpoint)
    qs._eval()
    config = json.loads((qs.eval_dir("log") / "config.json").read_text())
    assert config["store"] == str(qs.store) and Path(config["planners"][1]["name"]).is_absolute()

    monkeypatch.chdir(elsewhere)  # from another cwd: the recorded absolute paths
    pictures = _render(work / "runs/quickstart/eval/log", elsewhere / "a")
    assert len(pictures) == 2, pictures
    moved = tmp_path / "moved" / "qs"
    moved.parent.mkdir()
    shutil.move(work / "runs/quickstart", moved)  # the recorded paths are gone: found beside the eval folder
    assert [p.name for p in _render(moved / "eval" / "log", elsewhere / "b")] == [p.name for p in pictures]


@pytest.mark.slow  # seconds: left out of the quick tier
def test_an_eval_made_with_relative_paths_renders_from_anywhere(procedural_store, il_checkpoint, tmp_path, monkeypatch):
    # What older quickstarts (and any `ecd eval` given relative paths) recorded.
    work, elsewhere = tmp_path / "work", tmp_path / "elsewhere"
    work.mkdir()
    elsewhere.mkdir()
    _tree(work / "runs" / "qs", procedural_store, il_checkpoint)
    monkeypatch.chdir(work)
    _ok(["eval", "--store", "runs/qs/store", "--planners", "runs/qs/il-bicycle/checkpoint", "--planners", "idm",
         "--out", "runs/qs/eval/log", "--limit", "2", "--device", "cpu"])  # fmt: skip
    assert json.loads((work / "runs/qs/eval/log/config.json").read_text())["store"] == "runs/qs/store"
    monkeypatch.chdir(elsewhere)
    assert len(_render(work / "runs/qs/eval/log", elsewhere / "a")) == 2
    for decoy in ("store", "il-bicycle/checkpoint"):  # where the recorded paths point from here: empty folders
        (elsewhere / "runs" / "qs" / decoy).mkdir(parents=True)
    shutil.move(work / "runs", tmp_path / "moved")
    assert len(_render(tmp_path / "moved" / "qs" / "eval" / "log", elsewhere / "b")) == 2
    monkeypatch.chdir(tmp_path / "moved" / "qs" / "eval")  # a relative eval folder, from inside the tree
    assert len(_render(Path("log"), elsewhere / "c")) == 2


def test_locate_prefers_the_folder_that_fits(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    a, b = tmp_path / "x" / "data" / "store", tmp_path / "y" / "store"
    for p in (a, b):
        p.mkdir(parents=True)
    near = tmp_path / "y" / "eval" / "log"
    near.mkdir(parents=True)
    # recorded "data/store": y/store (nearer) only exists; x/data/store does not sit above `near`
    assert locate("data/store", near, lambda p: False, lambda p: True) == b
    assert locate(str(a), near, lambda p: p == a, lambda p: True) == a  # there and fits: itself
    assert locate(str(a), near, lambda p: p == b, lambda p: False) == b  # there, but another: the one that fits
    missing = tmp_path / "gone" / "nothing"
    assert locate(str(missing), near, lambda p: True, lambda p: True) == missing  # nothing found: as recorded
