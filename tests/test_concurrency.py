"""Two writers, one output: the second is refused at once, in one line naming the first, and
changes nothing; jobs of one array write side by side; a lock left by a killed writer is taken
over and its work resumed (pipeline/util/lock.py, docs/store.md "Concurrency").

Each race is made deterministic: the first writer runs in a process that pauses after its first
shard (or its first evaluation run) until the test lets it go, so the second one always meets a
live holder.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from procedural import write_scenarios
from typer.testing import CliRunner

from cli import app
from pipeline.store.loader import ScenarioStore
from pipeline.util import lock

runner = CliRunner()
PER_SHARD = 2

# Runs `ecd ARGS...` with TARGET (module:attribute, a function) wrapped so that the process writes
# READY after its first call returns and then waits for GO to exist.
_PAUSING = """
import pathlib, sys, time, importlib
module, attr, ready, go = sys.argv[1:5]
target = importlib.import_module(module)
real = getattr(target, attr)
calls = [0]
def paused(*a, **kw):
    out = real(*a, **kw)
    calls[0] += 1
    if calls[0] == 1:
        pathlib.Path(ready).write_text("1")
        while not pathlib.Path(go).exists():
            time.sleep(0.05)
    return out
setattr(target, attr, paused)
from cli import app
sys.argv = ["ecd", *sys.argv[5:]]
app()
"""


def _paused(tmp_path: Path, target: str, args: list[str], name: str = "a") -> tuple[subprocess.Popen, Path]:
    """A first writer, started and waited for until it paused holding its lock; returns it and its GO file."""
    module, attr = target.split(":")
    ready, go = tmp_path / f"{name}.ready", tmp_path / f"{name}.go"
    proc = subprocess.Popen([sys.executable, "-c", _PAUSING, module, attr, str(ready), str(go), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 120
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise AssertionError(f"the first writer did not pause: {proc.communicate()[1][-2000:]}")
        time.sleep(0.05)
    return proc, go


def _finish(proc: subprocess.Popen, go: Path) -> tuple[int, str, str]:
    go.write_text("1")
    out, err = proc.communicate(timeout=300)
    return proc.returncode, out, err


def _files(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_size for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("src")
    return (write_scenarios(d / "a.tfrecord", 8, seed=3, prefix="a"),
            write_scenarios(d / "b.tfrecord", 3, seed=4, prefix="b"))  # fmt: skip


def _ingest_args(src: Path, out: Path, *extra: str) -> list[str]:
    return ["ingest", str(src), "--out", str(out), "--records-per-shard", str(PER_SHARD), *extra]


def test_the_lock_refuses_a_second_holder_and_is_free_once_released(tmp_path):
    path = tmp_path / "x.lock"
    code = (f"import sys, time; from pipeline.util import lock; lock.acquire({str(path)!r}, 'x', ''); "
            "print('held', flush=True); time.sleep(60)")  # fmt: skip
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        found = lock.holder_of(path)
        assert found is not None and found.pid == holder.pid
        with pytest.raises(lock.WriterBusy, match=f"pid {holder.pid} on "):
            lock.acquire(path, "the output", "wait")
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert lock.holder_of(path) is None  # the kernel dropped it with the process
    left = lock.acquire(path, "the output", "wait")
    assert left is not None and left.pid == holder.pid  # taken over from the dead holder, who is named
    assert lock.holder_of(path).pid == os.getpid()
    lock.release(path)
    assert path.read_text() == ""  # released cleanly: an empty file


@pytest.mark.slow  # subprocesses
def test_two_ingests_of_different_sources_into_one_split_one_wins(sources, tmp_path):
    a, b = sources
    out = tmp_path / "store"
    proc, go = _paused(tmp_path, "pipeline.store.ingest_jobs:process_unit", _ingest_args(a, out))
    before = _files(out)
    res = runner.invoke(app, _ingest_args(b, out))
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and f"pid {proc.pid}" in lines[0], res.output
    assert "split 'train'" in lines[0] and "ingest into another --out" in lines[0]
    assert _files(out) == before  # the refused writer changed nothing
    code, _, err = _finish(proc, go)
    assert code == 0, err
    store = ScenarioStore(out)
    assert sorted(store.ids("train")) == [f"a-{k:05d}" for k in range(8)]  # the winner's scenarios, all of them
    check = runner.invoke(app, ["inspect", str(out), "--verify"])
    assert check.exit_code == 0, check.output


@pytest.mark.slow  # subprocesses
def test_two_identical_ingests_do_the_work_once(sources, tmp_path):
    a, _ = sources
    out = tmp_path / "store"
    proc, go = _paused(tmp_path, "pipeline.store.ingest_jobs:process_unit", _ingest_args(a, out))
    res = runner.invoke(app, _ingest_args(a, out))
    assert res.exit_code == 2 and "is being written by" in res.output, res.output
    code, _, err = _finish(proc, go)
    assert code == 0, err
    again = runner.invoke(app, _ingest_args(a, out))  # afterwards: the split is there, nothing is redone
    assert again.exit_code == 0 and "(4 already done)" in again.output, again.output


@pytest.mark.slow  # subprocesses
def test_two_jobs_of_one_array_write_side_by_side(sources, tmp_path):
    a, b = sources
    out = tmp_path / "store"
    args = [*_ingest_args(a, out), str(b)]  # two input files: job 0 takes a, job 1 takes b
    proc, go = _paused(
        tmp_path, "pipeline.store.ingest_jobs:process_unit", [*args, "--shard-index", "0", "--num-shards", "2"]
    )
    res = runner.invoke(app, [*args, "--shard-index", "1", "--num-shards", "2"])
    assert res.exit_code == 0, res.output  # another job of the array: not refused
    assert not (out / "manifest.json").exists()  # job 0 is not done yet
    code, _, err = _finish(proc, go)
    assert code == 0, err
    ids = sorted(ScenarioStore(out).ids("train"))
    assert ids == sorted([f"a-{k:05d}" for k in range(8)] + [f"b-{k:05d}" for k in range(3)])


@pytest.mark.slow  # subprocesses
def test_a_lock_left_by_a_killed_ingest_is_taken_over_and_the_work_resumed(sources, tmp_path):
    a, _ = sources
    out = tmp_path / "store"
    proc, _ = _paused(tmp_path, "pipeline.store.ingest_jobs:process_unit", _ingest_args(a, out))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    res = subprocess.run([sys.executable, "-m", "cli", *_ingest_args(a, out)], capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert f"taking over the lock of a writer that is gone (pid {proc.pid}" in res.stderr
    assert "(1 already done)" in res.stdout  # the killed writer's finished shard is kept
    reference = tmp_path / "reference"
    assert runner.invoke(app, _ingest_args(a, reference)).exit_code == 0
    shards = lambda s: {p.name: p.read_bytes() for p in (s / "scenarios" / "split=train").glob("*.parquet")}  # noqa: E731
    assert shards(out) == shards(reference)


@pytest.mark.slow  # subprocesses
def test_two_evaluations_into_one_folder(procedural_store, tmp_path):
    out = tmp_path / "eval"
    args = ["eval", "--store", str(procedural_store), "--split", "val", "--planners", "expert,constant-velocity",
            "--limit", "4", "--device", "cpu", "--out", str(out)]  # fmt: skip
    proc, go = _paused(tmp_path, "pipeline.evaluate:run_episodes", args)
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and f"pid {proc.pid}" in lines[0] and "choose another --out" in lines[0], res.output
    code, _, err = _finish(proc, go)
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert [r["planner"] for r in summary["runs"]] == ["expert", "constant-velocity"]
    again = runner.invoke(app, args)  # the holder is gone: the same evaluation resumes (every run done)
    assert again.exit_code == 0, again.output


def test_a_killed_tokenise_folder_is_refused_as_incomplete_with_the_command_that_finishes_it(
    procedural_store, tmp_path
):
    tokens = tmp_path / "tokens"
    res = runner.invoke(app, ["tokenise", "--store", str(procedural_store), "--split", "train", "--chunk", "2",
                              "--device", "cpu", "--out", str(tokens)])  # fmt: skip
    assert res.exit_code == 0, res.output
    (tokens / "manifest.json").unlink()  # as a tokenise killed before its last shard leaves the folder
    res = runner.invoke(app, ["train", "il", "--store", str(procedural_store), "--preset", "tiny", "--tokens",
                              str(tokens), "--out", str(tmp_path / "run")])  # fmt: skip
    assert res.exit_code == 2, res.output
    line = res.output.strip()
    assert "incomplete" in line and f"ecd tokenise --config {tokens / 'plan.json'} --out {tokens}" in line
    command = line.split("`")[1].split()  # the command the error names finishes the folder
    resumed = runner.invoke(app, [*command[1:], "--device", "cpu"])
    assert resumed.exit_code == 0 and (tokens / "manifest.json").is_file(), resumed.output
