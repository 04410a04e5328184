"""Faults (issue 26): a full disk and the other OS write errors, and Ctrl-C, in the stages.

Each gives one line (`error: ...`, exit 2; `interrupted: ...`, exit 130), leaves no temp file and
keeps the finished parts; the same command, run again once the cause is gone, resumes to what an
uninterrupted run makes. Faults are injected (a write function raising the OSError a full disk
raises) except in the tmpfs tests, which fill (or mount read-only) a real file system, and the
Ctrl-C tests, which send a real SIGINT to an `ecd ingest` process group.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch
from procedural import write_scenarios
from typer.testing import CliRunner

from cli import app
from pipeline.store.ingest_jobs import IngestConfig, run
from pipeline.store.loader import ScenarioStore
from pipeline.util.atomic import WriteError, atomic_path, write_errno

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()
ENOSPC = os.strerror(errno.ENOSPC)  # "No space left on device"
TORCH_FULL_DISK = "[enforce fail at inline_container.cc:672] . unexpected pos 576 vs 534"  # torch 2, a 2 MiB tmpfs


def _fail_after(monkeypatch, owner, name: str, n: int, exc: BaseException) -> list[int]:
    """owner.name works n times, then raises `exc` (a parquet writer first leaves half a file, as a
    full disk does). Returns the call counter."""
    real = getattr(owner, name)
    calls = [0]

    def fake(*args, **kwargs):
        calls[0] += 1
        if calls[0] > n:
            if name == "write_table":
                Path(args[1]).write_bytes(b"PAR1 half a shard")
            raise exc
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, fake)
    return calls


def _one_error_line(res, *needles: str) -> str:
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.output
    assert "Traceback" not in res.output
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _temps(root: Path) -> list[Path]:
    return [p for p in Path(root).rglob("*") if ".tmp-" in p.name]


def _shards(store: Path, split: str = "train") -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((store / "scenarios" / f"split={split}").glob("part-*.parquet"))}


def _store_entry(store: Path, split: str = "train") -> dict:
    entry = json.loads((store / "manifest.json").read_text())["splits"][split]
    entry.pop("code_version")
    return entry


def _ingest(source: Path, out: Path, per_shard: int, *extra: str):
    return runner.invoke(app, ["ingest", str(source), "--out", str(out), "--records-per-shard", str(per_shard), *extra])


@pytest.fixture(scope="module")
def reference(procedural_file, tmp_path_factory) -> Path:
    """The procedural file ingested without a fault, two scenarios per shard (6 shards)."""
    out = tmp_path_factory.mktemp("ref") / "store"
    run(IngestConfig(sources=(str(procedural_file),), out=out, records_per_shard=2))
    return out


# ------------------------------------------------------------------------- full disk, injected


def test_ingest_on_a_full_disk_says_how_much_more_it_needs_and_resumes(
    procedural_file, reference, tmp_path, monkeypatch
):
    out = tmp_path / "store"
    calls = _fail_after(monkeypatch, pq, "write_table", 2, OSError(errno.ENOSPC, ENOSPC))
    res = _ingest(procedural_file, out, 2)
    line = _one_error_line(
        res,
        "error: ecd ingest: cannot write ",
        "part-00000-00002.parquet",
        ENOSPC,
        "MiB more needed for 4 shards",
        "re-run the same command to resume",
    )
    assert str(out / "scenarios" / "split=train" / "part-00000-00002.parquet") in line
    assert calls[0] == 3 and not _temps(out) and len(_shards(out)) == 2 and not (out / "manifest.json").exists()

    monkeypatch.undo()  # space freed
    res = _ingest(procedural_file, out, 2)
    assert res.exit_code == 0 and "(2 already done)" in res.output, res.output
    assert _shards(out) == _shards(reference) and _store_entry(out) == _store_entry(reference)
    assert not _temps(out)


@pytest.mark.parametrize(
    ("code", "where"),
    [
        (errno.EROFS, "write_table"),
        (errno.EACCES, "write_table"),
        (errno.EMFILE, "write_table"),
        (errno.EDQUOT, "fsync"),  # network file systems report a quota at fsync or close
        (errno.ENOSPC, "replace"),
    ],
)
def test_each_os_write_error_is_one_line(code, where, procedural_file, reference, tmp_path, monkeypatch):
    out = tmp_path / "store"
    owner = pq if where == "write_table" else os
    real = getattr(owner, where)

    def fake(*args, **kwargs):  # the second shard's write fails (the plan and the first shard are written)
        written = os.readlink(f"/proc/self/fd/{args[0]}") if where == "fsync" else str(args[where == "write_table"])
        if Path(written).name.startswith("part-00000-00001.parquet"):
            raise OSError(code, os.strerror(code))
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, where, fake)
    res = _ingest(procedural_file, out, 2)
    _one_error_line(res, "error: ecd ingest: cannot write ", "part-00000-00001.parquet", os.strerror(code))
    assert not _temps(out) and len(_shards(out)) == 1
    monkeypatch.undo()
    assert _ingest(procedural_file, out, 2).exit_code == 0
    assert _shards(out) == _shards(reference)


@pytest.mark.slow  # seconds: tokenises three times
def test_tokenise_on_a_full_disk_resumes_to_the_same_tokens(procedural_store, tmp_path, monkeypatch):
    ids = ScenarioStore(procedural_store).ids("val")[:2]
    subset = tmp_path / "subset.json"
    subset.write_text(json.dumps({"ids": ids}))
    args = ["tokenise", "--store", str(procedural_store), "--split", "val", "--subset", str(subset), "--chunk", "1",
            "--device", "cpu", "--out"]  # fmt: skip
    assert runner.invoke(app, [*args, str(tmp_path / "ref")]).exit_code == 0
    out = tmp_path / "tok"
    _fail_after(monkeypatch, pq, "write_table", 1, OSError(errno.ENOSPC, ENOSPC))
    _one_error_line(
        runner.invoke(app, [*args, str(out)]),
        "error: ecd tokenise: cannot write ",
        str(out / "part-00001.parquet"),
        ENOSPC,
    )
    assert not _temps(out) and (out / "part-00000.parquet").is_file() and not (out / "manifest.json").exists()
    monkeypatch.undo()
    res = runner.invoke(app, [*args, str(out)])
    assert res.exit_code == 0, res.output

    def manifest(d: Path) -> dict:
        m = json.loads((d / "manifest.json").read_text())
        m.pop("code_version")
        return m

    assert manifest(out) == manifest(tmp_path / "ref")
    for name in manifest(out)["shards"]:
        assert (out / name).read_bytes() == (tmp_path / "ref" / name).read_bytes()


@pytest.mark.slow  # about a second: evaluates twice
def test_eval_on_a_full_disk_resumes_to_the_same_episodes(procedural_store, tmp_path, monkeypatch):
    args = ["eval", "--store", str(procedural_store), "--planners", "constant-velocity", "--limit", "2", "--device",
            "cpu", "--out"]  # fmt: skip
    assert runner.invoke(app, [*args, str(tmp_path / "ref")]).exit_code == 0
    out = tmp_path / "ev"
    # the run's table is written, the joined episodes.parquet is not
    _fail_after(monkeypatch, pq, "write_table", 1, OSError(errno.ENOSPC, ENOSPC))
    _one_error_line(
        runner.invoke(app, [*args, str(out)]), "error: ecd eval: cannot write ", str(out / "episodes.parquet"), ENOSPC
    )
    assert not _temps(out) and not (out / "episodes.parquet").exists()
    monkeypatch.undo()
    res = runner.invoke(app, [*args, str(out)])
    assert res.exit_code == 0, res.output
    assert pq.read_table(out / "episodes.parquet").equals(pq.read_table(tmp_path / "ref" / "episodes.parquet"))
    assert not _temps(out)


@pytest.fixture(scope="module")
def tokens(procedural_store, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tok") / "tok"
    args = ["tokenise", "--store", str(procedural_store), "--split", "val", "--chunk", "3", "--device", "cpu", "--out"]
    res = runner.invoke(app, [*args, str(out)])
    assert res.exit_code == 0, res.output
    return out


def _train_args(store: Path, tokens: Path, out: Path) -> list[str]:
    return ["train", "il", "--store", str(store), "--split", "val", "--tokens", str(tokens), "--out", str(out),
            "--preset", "tiny", "--epochs", "2", "--batch-size", "256", "--val-every", "0",
            "--device", "cpu"]  # fmt: skip


@pytest.mark.slow  # seconds: trains three times
def test_training_on_a_full_disk_resumes_to_the_same_weights(procedural_store, tokens, tmp_path, monkeypatch):
    """torch.save (not an atomic_path write): the CLI's last-resort handler gives the one line."""
    ref = tmp_path / "ref"
    assert runner.invoke(app, _train_args(procedural_store, tokens, ref)).exit_code == 0
    out = tmp_path / "run"
    # epoch 1's checkpoint (model.pt, trainer.pt) is written, epoch 2's model.pt is not
    _fail_after(monkeypatch, torch, "save", 2, OSError(errno.ENOSPC, ENOSPC))
    _one_error_line(
        runner.invoke(app, _train_args(procedural_store, tokens, out)),
        f"error: ecd train il: cannot write a file under {out}: {ENOSPC}",
        "re-run the same command with --resume to continue",
    )
    assert not [p for p in out.iterdir() if p.name.startswith(".checkpoint.")] and not _temps(out)
    assert not (out / "summary.json").exists()
    monkeypatch.undo()
    res = runner.invoke(app, [*_train_args(procedural_store, tokens, out), "--resume"])
    assert res.exit_code == 0, res.output
    done, whole = (json.loads((d / "summary.json").read_text()) for d in (out, ref))
    assert done["epochs"] == 2 and done["weights_sha256"] == whole["weights_sha256"]


@pytest.mark.slow  # seconds: trains
def test_torch_saves_failure_on_a_full_disk_is_one_line(procedural_store, tokens, tmp_path, monkeypatch):
    """What torch.save really raises when the disk fills (a RuntimeError of its C++ writer)."""
    out = tmp_path / "run"
    _fail_after(monkeypatch, torch, "save", 0, RuntimeError(TORCH_FULL_DISK))
    _one_error_line(
        runner.invoke(app, _train_args(procedural_store, tokens, out)),
        f"error: ecd train il: cannot write a file under {out}: PyTorch's writer failed",
        "no space left on device",
    )
    monkeypatch.undo()  # stopped before its first checkpoint: --resume starts the same run over
    res = runner.invoke(app, [*_train_args(procedural_store, tokens, out), "--resume"])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "summary.json").read_text())["epochs"] == 2


# ------------------------------------------------------------------------- the pieces


def test_write_errno_reads_the_errno_or_the_message():
    assert write_errno(OSError(errno.ENOSPC, ENOSPC)) == errno.ENOSPC
    assert write_errno(OSError("Error writing bytes to file. Detail: [errno 28] No space left on device")) == 28
    assert write_errno(OSError("IOError: Disk quota exceeded")) == errno.EDQUOT
    assert write_errno(OSError(errno.ENOENT, "No such file or directory")) is None
    assert write_errno(ValueError(ENOSPC)) is None


def test_atomic_path_names_the_target_and_removes_the_temp(tmp_path):
    target = tmp_path / "sub" / "x.bin"
    with pytest.raises(WriteError, match=f"cannot write {target}: {ENOSPC}; free space"), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise OSError(errno.ENOSPC, ENOSPC)
    assert list(target.parent.iterdir()) == []
    err = pickle.loads(pickle.dumps(WriteError(str(target), errno.EDQUOT).needing("about 1.0 MiB more needed")))
    assert type(err) is WriteError and err.code == errno.EDQUOT and "about 1.0 MiB more needed" in err.one_line()
    with pytest.raises(FileNotFoundError), atomic_path(target):  # a read of another file: not a write error
        open(tmp_path / "missing", "rb")  # noqa: SIM115


def test_ctrl_c_in_a_stage_is_one_line_and_resumes(procedural_file, reference, tmp_path, monkeypatch):
    """KeyboardInterrupt (what Ctrl-C raises in the main process) in the middle of a shard's write."""
    out = tmp_path / "store"
    _fail_after(monkeypatch, pq, "write_table", 3, KeyboardInterrupt())
    res = _ingest(procedural_file, out, 2)
    assert res.exit_code == 130, res.output
    assert res.output.strip().splitlines() == [
        "interrupted: ecd ingest stopped; finished parts are kept: re-run the same command to resume"
    ]
    assert not _temps(out) and len(_shards(out)) == 3
    monkeypatch.undo()
    res = _ingest(procedural_file, out, 2)
    assert res.exit_code == 0 and "(3 already done)" in res.output, res.output
    assert _shards(out) == _shards(reference)


# ------------------------------------------------------------------------- a real file system


def _mount(where: Path, options: str) -> None:
    where.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs privileges): {proc.stderr.strip() or proc.returncode}")


@pytest.fixture
def tmpfs(tmp_path):
    """A mount point; the test mounts it (skipped without the privilege), unmounted afterwards."""
    where = tmp_path / "mnt"
    yield where
    if os.path.ismount(where):
        subprocess.run(["umount", "-l", str(where)], check=False)


@pytest.mark.slow  # seconds: worker processes, 45 scenarios
def test_a_real_full_tmpfs_with_workers_and_its_resume(tmp_path, tmpfs):
    source = write_scenarios(tmp_path / "in.tfrecord", 45, seed=5, prefix="full")
    ref = tmp_path / "ref"
    run(IngestConfig(sources=(str(source),), out=ref, records_per_shard=3))  # 15 shards, about 2.2 MiB
    _mount(tmpfs, "size=2m")
    out = tmpfs / "store"
    res = _ingest(source, out, 3, "--workers", "2")
    _one_error_line(
        res,
        "error: ecd ingest: cannot write ",
        str(out / "scenarios" / "split=train" / "part-00000-"),
        f".parquet: {ENOSPC} (about ",
        "MiB more needed for ",
        "free space on that file system",
    )
    assert not _temps(out) and 0 < len(_shards(out)) < 15
    subprocess.run(["mount", "-o", "remount,size=16m", str(tmpfs)], check=True)  # space freed
    res = _ingest(source, out, 3, "--workers", "2")
    assert res.exit_code == 0, res.output
    assert _shards(out) == _shards(ref) and _store_entry(out) == _store_entry(ref) and not _temps(out)


def test_a_real_read_only_file_system_is_one_line(procedural_file, tmpfs):
    _mount(tmpfs, "ro,size=1m")
    _one_error_line(
        _ingest(procedural_file, tmpfs / "store", 2),
        "error: ecd ingest: cannot write ",
        str(tmpfs),
        os.strerror(errno.EROFS),
    )


# ------------------------------------------------------------------------- Ctrl-C, a real SIGINT

RECORDS, PER_SHARD = 90, 3


@pytest.fixture(scope="module")
def many_shards(tmp_path_factory) -> tuple[Path, Path]:
    """A source of 30 shards and its store from an uninterrupted ingest."""
    root = tmp_path_factory.mktemp("sigint")
    source = write_scenarios(root / "in.tfrecord", RECORDS, seed=13, prefix="int")
    run(IngestConfig(sources=(str(source),), out=root / "ref", records_per_shard=PER_SHARD))
    return source, root / "ref"


@pytest.mark.slow  # a subprocess, seconds
@pytest.mark.parametrize("workers", [2, 1])
def test_ctrl_c_stops_ingest_with_one_line_and_it_resumes(workers, many_shards, tmp_path):
    source, ref = many_shards
    out = tmp_path / "store"
    cmd = [sys.executable, "-m", "cli", "ingest", str(source), "--out", str(out), "--records-per-shard",
           str(PER_SHARD), "--workers", str(workers)]  # fmt: skip
    # its own process group, as a shell's foreground job: the terminal's Ctrl-C reaches every process of it
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    shard_dir = out / "scenarios" / "split=train"
    deadline = time.monotonic() + 120
    while not (shard_dir.is_dir() and any(shard_dir.glob("part-*.parquet"))) and proc.poll() is None:
        assert time.monotonic() < deadline, "no shard after 120 s"
        time.sleep(0.005)
    assert proc.poll() is None, "the ingest finished before the Ctrl-C"
    os.killpg(proc.pid, signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert stderr.splitlines() == [
        "interrupted: ecd ingest stopped; finished parts are kept: re-run the same command to resume"
    ], stderr
    kept = len(_shards(out))
    assert 0 < kept < RECORDS // PER_SHARD and not (out / "manifest.json").exists()
    assert not _temps(out)  # no half-written shard, under a final name or a temporary one

    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert f"({kept} already done)" in res.stdout
    assert _shards(out) == _shards(ref) and _store_entry(out) == _store_entry(ref)
