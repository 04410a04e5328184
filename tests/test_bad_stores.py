"""Damaged stores and awkward outputs (issue 11, part 2): one `error:` line, exit 2, nothing changed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from procedural import make_scenario, write_scenarios
from typer.testing import CliRunner

from cli import app
from pipeline.store.loader import ScenarioStore
from pipeline.womd.example_proto import encode_example
from pipeline.womd.features import scenario_to_features
from pipeline.womd.tfrecord import TFRecordWriter

runner = CliRunner()


def _fails(args: list[str], needle: str) -> str:
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert needle in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "Traceback" not in res.output
    return res.stderr


@pytest.fixture
def store(tmp_path) -> Path:
    src = write_scenarios(tmp_path / "val.tfrecord", 6, seed=5, prefix="v")
    out = tmp_path / "store"
    assert runner.invoke(app, ["ingest", str(src), "--out", str(out), "--split", "val",
                               "--records-per-shard", "3"]).exit_code == 0  # fmt: skip
    return out


def _readers(store: Path, tmp_path: Path) -> list[list[str]]:
    return [
        ["inspect", str(store)],
        ["eval", "--store", str(store), "--out", str(tmp_path / "ev"), "--device", "cpu"],
        ["sample", "--store", str(store), "--split", "val", "--k", "2", "--out", str(tmp_path / "s.json")],
    ]


@pytest.mark.parametrize("damage", ["truncated", "missing", "foreign"])
def test_a_damaged_shard_names_the_shard_and_split(store, tmp_path, damage):
    shard = sorted((store / "scenarios" / "split=val").glob("*.parquet"))[1]
    if damage == "truncated":
        shard.write_bytes(shard.read_bytes()[:2000])
    elif damage == "missing":
        shard.unlink()
    else:
        shard.write_bytes(b"PAR1 this is not parquet PAR1")
    for args in _readers(store, tmp_path):
        err = _fails(args, str(shard))
        assert "split 'val'" in err and "ecd ingest" in err
    assert not (tmp_path / "ev").exists() and not (tmp_path / "s.json").exists()


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda m: {}, "not an ecd scenario store manifest"),
        (lambda m: [1, 2], "not an ecd scenario store manifest"),
        (lambda m: {**m, "schema_version": 99}, "schema version 99"),
        (lambda m: {**m, "format": "other"}, "format 'other'"),
        (lambda m: {**m, "splits": {"val": {"shards": []}}}, "field 'num_scenarios' missing"),
    ],
)
def test_a_bad_manifest_is_refused_by_every_reader(store, tmp_path, edit, needle):
    path = store / "manifest.json"
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))
    for args in _readers(store, tmp_path):
        _fails(args, needle)


def test_out_naming_a_file_and_empty_or_unreadable_inputs(tmp_path):
    src = write_scenarios(tmp_path / "a.tfrecord", 2, seed=1, prefix="a")
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    _fails(["ingest", str(src), "--out", str(afile)], "is a file; ecd ingest writes a folder there")  # cli.check_out
    _fails(["eval", "--store", str(tmp_path / "x"), "--out", str(afile)], "")  # no store: refused, file kept
    assert afile.read_text() == "keep me"
    empty = tmp_path / "empty.tfrecord"
    empty.write_bytes(b"")
    _fails(["ingest", str(empty), "--out", str(tmp_path / "s1")], "empty file")
    assert not (tmp_path / "s1").exists()  # no plan.json left behind
    folder = tmp_path / "dir.tfrecord"
    folder.mkdir()
    (folder / "x").write_text("")
    res = runner.invoke(app, ["ingest", str(folder / "x"), "--out", str(tmp_path / "s2")])
    assert res.exit_code == 2 and not (tmp_path / "s2").exists()


def test_a_roadgraph_without_valid_points_is_rejected(tmp_path):
    bad = scenario_to_features(make_scenario(4, "no-roads"))
    bad["roadgraph_samples/valid"] = np.zeros_like(bad["roadgraph_samples/valid"])
    path = tmp_path / "nr.tfrecord"
    with TFRecordWriter(path) as w:
        w.write(encode_example(bad))
        w.write(encode_example(scenario_to_features(make_scenario(5, "fine"))))
    _fails(["ingest", str(path), "--out", str(tmp_path / "s")], "no valid roadgraph point")
    res = runner.invoke(app, ["ingest", str(path), "--out", str(tmp_path / "s"), "--skip-bad"])
    assert res.exit_code == 0, res.output  # the failed split starts over with --skip-bad
    assert ScenarioStore(tmp_path / "s").ids("train") == ["fine"]
    rejects = (tmp_path / "s" / "rejects" / "split=train.jsonl").read_text()
    assert "roadgraph_samples/valid" in rejects


def test_a_failed_ingest_does_not_lock_its_split(tmp_path, store):
    good = write_scenarios(tmp_path / "g.tfrecord", 2, seed=9, prefix="g")
    broken = tmp_path / "broken.tfrecord"
    broken.write_bytes(good.read_bytes()[:-7])  # the last record truncated
    _fails(["ingest", str(broken), "--out", str(store), "--split", "train"], "broken.tfrecord")
    res = runner.invoke(app, ["ingest", str(good), "--out", str(store), "--split", "train"])  # a fixed file
    assert res.exit_code == 0, res.output
    reader = ScenarioStore(store)
    assert reader.splits == ["train", "val"] and len(reader.ids("train")) == 2 and len(reader.ids("val")) == 6
    assert np.isfinite(reader.load("val", reader.ids("val")).log.xyz.numpy()).all()  # the finished split untouched


def test_a_png_of_an_episode_shorter_than_three_steps(tmp_path):
    from simkit import constant_speed_track, edge_line
    from simkit import make_scenario as hand_scenario

    from pipeline.viz.rollout_frames import render_rollout
    from sim.closed_loop import rollout
    from sim.config import SimConfig
    from sim.env import Simulator
    from sim.planners import ExpertPlanner

    parked = constant_speed_track(0.0, 0.0, 0.0, 0.0)  # a zero-length route: arrives at the first step
    sc = hand_scenario([parked], [(4.5, 2.0)], edges=[edge_line(-20.0, 20.0, 5.0, False)])
    r = rollout(Simulator(sc, SimConfig(dynamics="delta")), ExpertPlanner("delta"), record=True)
    assert int(r.final.steps[0]) < 3
    path = render_rollout(sc, r, 0, tmp_path / "short.png", title="short", dpi=30)
    assert path.stat().st_size > 0


@pytest.mark.slow  # seconds: left out of the quick tier
def test_checkpoints_are_ordinary_folders_and_subsets_match_by_file(procedural_store, tmp_path, monkeypatch):
    subset = tmp_path / "subset.json"
    assert (
        runner.invoke(app, ["sample", "--store", str(procedural_store), "--k", "3", "--out", str(subset)]).exit_code
        == 0
    )
    run = tmp_path / "run"
    args = ["train", "--store", str(procedural_store), "--preset", "tiny", "--epochs", "2", "--batch-size", "64",
            "--val-every", "0", "--device", "cpu", "--out", str(run)]  # fmt: skip
    res = runner.invoke(app, [*args, "--subset", str(subset), "--stop-after-steps", "1"])
    assert res.exit_code == 0, res.output
    assert (run / "checkpoint").stat().st_mode & 0o777 == 0o755 & ~_umask()
    # a row logged after the checkpoint (as by a kill during validation) is not kept twice on resume
    with (run / "losses.csv").open("a") as f:
        f.write("0,99,0,0.001,1.0,0.1,0.1\n")
    monkeypatch.chdir(tmp_path)  # the same subset file by a relative path
    res = runner.invoke(app, [*args, "--subset", "subset.json", "--resume"])
    assert res.exit_code == 0, res.output
    steps = [int(line.split(",")[1]) for line in (run / "losses.csv").read_text().splitlines()[1:]]
    assert steps == sorted(set(steps)) and 99 not in steps


def _umask() -> int:
    import os

    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_inspect_counts_valid_roadgraph_points_and_takes_true_medians(store):
    import polars as pl

    res = runner.invoke(app, ["inspect", str(store)])
    assert res.exit_code == 0, res.output
    frame = pl.read_parquet(str(store / "scenarios" / "split=val" / "*.parquet"))
    speeds = frame["sdc_speed_current"].to_numpy()
    line = next(x for x in res.output.splitlines() if x.strip().startswith("sdc_speed_current"))
    median = float(line.split()[3])  # columns: mean, min, median, max
    assert median == pytest.approx(float(np.median(speeds)), abs=0.006)  # 6 scenarios: the mean of the middle two
    valid = [int(np.frombuffer(b, np.bool_).sum()) for b in frame["rg_valid"].to_list()]
    line = next(x for x in res.output.splitlines() if x.strip().startswith("roadgraph_points_valid"))
    assert float(line.split()[1]) == pytest.approx(np.mean(valid), abs=0.006)
    res = runner.invoke(app, ["inspect", str(store), "--per-scenario", "--split", "val"])
    assert res.exit_code == 0, res.output
    rows = [x for x in res.output.splitlines() if x.startswith("| v")]
    assert len(rows) == 6 and rows[0].split("|")[2].strip() == str(frame["sdc_index"][0])
    _fails(["inspect", str(store), "--per-scenario", "--split", "test"], "no split 'test'")


def _dying_unit(unit, cfg):
    """process_unit for a worker that is killed (as by the OOM killer) on its third unit."""
    import os
    import signal

    from pipeline.store import ingest_jobs

    if unit.chunk == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    return ingest_jobs.process_unit(unit, cfg)


@pytest.mark.slow
def test_a_killed_worker_is_one_line_and_the_run_resumes(tmp_path, monkeypatch):
    from pipeline.store import ingest_jobs

    src = write_scenarios(tmp_path / "w.tfrecord", 12, seed=2, prefix="w")
    out = tmp_path / "store"
    monkeypatch.setattr(ingest_jobs, "process_unit", _dying_unit)
    res = runner.invoke(app, ["ingest", str(src), "--out", str(out), "--workers", "2", "--records-per-shard", "2"])
    assert res.exit_code == 2 and "worker process died" in res.stderr and "re-run the same command" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    monkeypatch.undo()
    res = runner.invoke(app, ["ingest", str(src), "--out", str(out), "--workers", "2", "--records-per-shard", "2"])
    assert res.exit_code == 0, res.output
    assert len(ScenarioStore(out).ids("train")) == 12


@pytest.mark.slow
def test_killing_ingest_stops_its_workers(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    src = write_scenarios(tmp_path / "k.tfrecord", 150, seed=3, prefix="k")
    cmd = [sys.executable, "-m", "cli", "ingest", str(src), "--out", str(tmp_path / "s"), "--workers", "2",
           "--records-per-shard", "2"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: list[int] = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(children) < 2 and proc.poll() is None:
        out = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout
        children = [int(p) for p in out.split()]
        time.sleep(0.05)
    assert proc.poll() is None and children, "the workers did not start"
    time.sleep(1.0)  # let them initialise
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 20
    alive = children
    while alive and time.monotonic() < deadline:
        alive = [p for p in alive if os.path.exists(f"/proc/{p}") and "zombie" not in _state(p)]
        time.sleep(0.1)
    assert not alive, f"workers {alive} outlived their parent"


def _state(pid: int) -> str:
    try:
        return open(f"/proc/{pid}/status").read().split("State:")[1].split("\n")[0].lower()
    except (OSError, IndexError):
        return "zombie"
