"""Resumption after a real kill, determinism across worker counts, and job arrays."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from procedural import write_scenarios

from pipeline.store.ingest_jobs import IngestConfig, run
from pipeline.store.loader import ScenarioStore

RECORDS, PER_SHARD = 150, 3


@pytest.fixture(scope="module")
def big_file(tmp_path_factory) -> Path:
    return write_scenarios(tmp_path_factory.mktemp("big") / "big.tfrecord", RECORDS, seed=11, prefix="big")


@pytest.fixture(scope="module")
def reference(big_file, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "store"
    run(IngestConfig(sources=(str(big_file),), out=out, records_per_shard=PER_SHARD))
    return out


def _shards(store: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((store / "scenarios" / "split=train").glob("part-*.parquet"))}


def _manifest_without_code(store: Path) -> dict:
    m = json.loads((store / "manifest.json").read_text())
    for entry in m["splits"].values():
        entry.pop("code_version")
    return m


def _cmd(big_file: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "cli", "ingest", str(big_file), "--out", str(out),
            "--records-per-shard", str(PER_SHARD)]  # fmt: skip


# The same ingest in a process that SIGKILLs itself half-way through writing its (KILL_AT + 1)-th
# shard: a real kill at a known point (no race with a fast machine finishing first), leaving a
# half-written temporary file behind.
KILL_AT = 3
_KILLING = """
import os, signal, sys
import pipeline.store.ingest_jobs as ingest
done = [0]
real = ingest.pq.write_table
def write_table(table, where, **kw):
    if done[0] == {k}:
        with open(where, "wb") as f:
            f.write(b"PAR1 half a shard")
        os.kill(os.getpid(), signal.SIGKILL)
    real(table, where, **kw)
    done[0] += 1
ingest.pq.write_table = write_table
from cli import app
sys.argv = ["ecd", *sys.argv[1:]]
app()
"""


@pytest.mark.slow
def test_killed_ingest_resumes_to_the_same_store(big_file, reference, tmp_path):
    out = tmp_path / "store"
    args = _cmd(big_file, out)[3:]  # after `python -m cli`
    proc = subprocess.run([sys.executable, "-c", _KILLING.format(k=KILL_AT), *args], capture_output=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    shard_dir = out / "scenarios" / "split=train"
    assert len(list(shard_dir.glob("part-*.parquet"))) == KILL_AT
    assert not (out / "manifest.json").exists()
    assert [p for p in shard_dir.iterdir() if ".tmp-" in p.name]  # the half-written shard
    with pytest.raises(Exception, match="no manifest"):
        ScenarioStore(out)  # a half-made store is never read

    res = subprocess.run(_cmd(big_file, out), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert f"({KILL_AT} already done)" in res.stdout
    assert _shards(out) == _shards(reference)  # byte-identical shards
    assert (
        _manifest_without_code(out)["splits"]["train"]["shards"]
        == _manifest_without_code(reference)["splits"]["train"]["shards"]
    )
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]


@pytest.mark.slow  # worker processes
def test_workers_do_not_change_the_store(big_file, reference, tmp_path):
    out = tmp_path / "store"
    run(IngestConfig(sources=(str(big_file),), out=out, records_per_shard=PER_SHARD), workers=2)
    assert _shards(out) == _shards(reference)


@pytest.mark.slow  # seconds: left out of the quick tier
def test_rerun_of_a_finished_ingest_is_a_no_op(big_file, reference, tmp_path):
    out = tmp_path / "store"
    cfg = IngestConfig(sources=(str(big_file),), out=out, records_per_shard=PER_SHARD)
    run(cfg)
    before = _shards(out)
    again = run(cfg)
    assert again.units_done_before == again.num_shards and _shards(out) == before


def test_job_array_builds_the_manifest_when_the_last_job_ends(tmp_path):
    files = [write_scenarios(tmp_path / f"in-{i}.tfrecord", 4, seed=20 + i, prefix=f"f{i}") for i in range(3)]
    out = tmp_path / "store"
    srcs = tuple(str(f) for f in files)
    first = run(IngestConfig(sources=srcs, out=out, shard_index=1, num_shards=2))
    assert not first.finalized and not (out / "manifest.json").exists()
    second = run(IngestConfig(sources=srcs, out=out, shard_index=0, num_shards=2))
    assert second.finalized
    store = ScenarioStore(out)
    assert sorted(store.ids("train")) == sorted(f"f{i}-{k:05d}" for i in range(3) for k in range(4))
    single = tmp_path / "single"
    run(IngestConfig(sources=srcs, out=single))
    assert _shards(out) == _shards(single)  # same units, same bytes, whoever wrote them
