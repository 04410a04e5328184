"""`ecd bench scale`: the whole pipeline at WOMD-like sizes, with peak memory per stage.

Input: posed copies of the real tf.Example record (as `ecd bench ingest` makes them), written once
as TFRecord files of `FILE_RECORDS` records; size N reads the first N / FILE_RECORDS files. Per
size, every stage runs as its own `ecd` process (so its peak memory is its own):

    ingest --workers W (each W; the last store is kept), tokenise (bicycle), one IL epoch with
    --data stream (tiny preset, batch 3,000), evaluation of every scenario by that checkpoint
    (reactive agents, batch 256)

Peak memory is the stage's largest process's peak resident set (`os.wait4`; for ingest with
workers the largest of the parent and each worker). Results go to
OUT/results/<size>-<stage>.json as each stage finishes, so a re-run skips finished stages and
re-runs an interrupted one from scratch; OUT/scale.md is the table. A size's store and tokens are
deleted once its stages are done (disk: ~0.33 MB of store and ~0.05 MB of tokens per scenario),
the input files (1.2 MB per scenario) at the end unless --keep-input.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.bench.ingest_bench import DEFAULT_SOURCE, moved
from pipeline.util.atomic import atomic_path, write_json_atomic
from pipeline.util.input_error import InputError
from pipeline.womd.features import decode_scenario, encode_scenario, fallback_scenario_id
from pipeline.womd.tfrecord import TFRecordWriter, iter_records

FILE_RECORDS = 1000


@dataclass(frozen=True)
class BenchScaleConfig:
    out: Path = Path("runs/bench-scale")
    sizes: tuple[int, ...] = (2000, 5000, 20000)
    workers: tuple[int, ...] = (1, 2)
    source: Path = DEFAULT_SOURCE
    preset: str = "tiny"
    batch_size: int = 3000  # IL samples per step
    agents: str = "reactive"
    eval_batch: int = 256  # scenarios simulated together (memory grows with it, not with the store)
    keep_input: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.sizes or min(self.sizes) < 1 or any(s % FILE_RECORDS and s > FILE_RECORDS for s in self.sizes):
            raise InputError(f"--sizes: positive, and multiples of {FILE_RECORDS} above it, got {self.sizes}")


def _inputs(cfg: BenchScaleConfig) -> list[Path]:
    """TFRecord files of posed copies for the largest size (made once; each file written atomically)."""
    folder = cfg.out / "input"
    folder.mkdir(parents=True, exist_ok=True)
    first = next(iter(iter_records(cfg.source)), None)
    if first is None:
        raise InputError(f"{cfg.source}: no records")
    base = decode_scenario(first[1], fallback_scenario_id(cfg.source, 0))
    biggest = max(cfg.sizes)
    files = []
    for f in range(-(-biggest // FILE_RECORDS)):
        path = folder / f"copies-{f:05d}.tfrecord"
        files.append(path)
        if path.is_file():
            continue
        rng = np.random.default_rng([cfg.seed, f])
        with atomic_path(path) as tmp, TFRecordWriter(tmp) as w:
            for k in range(f * FILE_RECORDS, min(biggest, (f + 1) * FILE_RECORDS)):
                theta, dx, dy = rng.uniform(-np.pi, np.pi), *rng.uniform(-5000, 5000, 2)
                copy = dataclasses.replace(moved(base, theta, dx, dy), scenario_id=f"{base.scenario_id}-{k:06d}")
                w.write(encode_scenario(copy))
        print(f"input: wrote {path.name}", flush=True)
    return files


def _run(argv: list[str], log: Path) -> dict:
    """Run `ecd ARGV` as a child process; its seconds and peak RSS (largest process) in MB."""
    start = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "cli", *argv], stdout=out, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - start
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        tail = log.read_text()[-1500:]
        raise InputError(f"bench scale: `ecd {' '.join(argv)}` failed with exit code {code} (log {log}): {tail}")
    return {"seconds": round(seconds, 2), "peak_rss_mb": round(usage.ru_maxrss / 1024, 1)}


def _stage(cfg: BenchScaleConfig, size: int, name: str, argv: list[str], extra=None,
           output: Path | None = None) -> dict:  # fmt: skip
    """Run one stage unless its result exists; a stage interrupted before is re-run from scratch
    (its partial `output` removed), so every time recorded is one whole run."""
    path = cfg.out / "results" / f"{size:06d}-{name}.json"
    if path.is_file():
        return json.loads(path.read_text())
    if output is not None:
        shutil.rmtree(output, ignore_errors=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    print(f"size {size}: {name} ...", flush=True)
    result = {"size": size, "stage": name, "argv": argv, **_run(argv, cfg.out / "results" / f"{size:06d}-{name}.log")}
    result["finished"] = time.time()
    if extra is not None:
        result.update(extra())
    write_json_atomic(path, result)
    print(f"size {size}: {name} {result['seconds']:.1f} s, peak {result['peak_rss_mb']:.0f} MB", flush=True)
    return result


def run_size(cfg: BenchScaleConfig, size: int, files: list[Path]) -> list[dict]:
    work = cfg.out / f"size-{size}"
    results = sorted((cfg.out / "results").glob(f"{size:06d}-*"))
    if results and not work.is_dir():  # its store is gone (a finished size re-run): start it over
        for path in results:
            path.unlink()
    sources = [str(p) for p in files[: -(-size // FILE_RECORDS)]]
    rows = []
    store = None
    if size < FILE_RECORDS:  # a size below one file: a prefix of the first file
        work.mkdir(parents=True, exist_ok=True)
        prefix = work / "input-prefix.tfrecord"
        if not prefix.is_file():
            with atomic_path(prefix) as tmp, TFRecordWriter(tmp) as out:
                for _, data in iter_records(files[0], stop_index=size):
                    out.write(data)
        sources = [str(prefix)]
    for w in cfg.workers:
        store = work / f"store-w{w}"
        argv = ["ingest", *sources, "--out", str(store), "--split", "train", "--workers", str(w)]
        rows.append(_stage(cfg, size, f"ingest-w{w}", argv, lambda s=store: {"store_bytes": _bytes(s)}, store))
        if w != cfg.workers[-1]:
            shutil.rmtree(store, ignore_errors=True)  # keep one store on disk
    tokens, run = work / "tokens", work / "il"
    rows.append(_stage(cfg, size, "tokenise", ["tokenise", "--store", str(store), "--split", "train", "--out",
                                               str(tokens), "--device", "cpu"],
                       lambda: {"rows": json.loads((tokens / "manifest.json").read_text())["total_rows"],
                                "token_bytes": _bytes(tokens)}, tokens))  # fmt: skip
    rows.append(_stage(cfg, size, "il-epoch-stream", [
        "train", "il", "--store", str(store), "--split", "train", "--tokens", str(tokens), "--out",
        str(run), "--preset", cfg.preset, "--epochs", "1", "--batch-size", str(cfg.batch_size), "--data", "stream",
        "--val-every", "0", "--device", "cpu"],
        lambda: {"steps": json.loads((run / "summary.json").read_text())["steps"]}, run))  # fmt: skip
    evaluation = work / "eval"
    rows.append(_stage(cfg, size, f"eval-{cfg.agents}", [
        "eval", "--store", str(store), "--split", "train", "--planners", str(run / "checkpoint"), "--agents",
        cfg.agents, "--batch", str(cfg.eval_batch), "--out", str(evaluation), "--device", "cpu"],
        lambda: {"episodes": json.loads((evaluation / "timing.json").read_text())["episodes"]},
        evaluation))  # fmt: skip
    shutil.rmtree(work, ignore_errors=True)
    return rows


def _bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def table(rows: list[dict]) -> str:
    lines = [
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "",
        "| scenarios | stage | seconds | per second | peak RSS [MB] | notes |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        n = r["size"]
        if r["stage"].startswith("ingest"):
            rate, note = f"{n / r['seconds']:.1f} scenarios", f"store {r['store_bytes'] / 2**20:.0f} MiB"
        elif r["stage"] == "tokenise":
            rate, note = f"{r['rows'] / r['seconds']:.0f} rows", f"{r['rows']} rows, {r['token_bytes'] / 2**30:.2f} GiB"
        elif r["stage"].startswith("il"):
            rate, note = f"{r['steps'] / r['seconds']:.2f} steps", f"{r['steps']} steps"
        else:
            rate, note = f"{r['episodes'] / r['seconds']:.1f} episodes", f"{r['episodes']} episodes"
        lines.append(f"| {n} | {r['stage']} | {r['seconds']:.1f} | {rate} | {r['peak_rss_mb']:.0f} | {note} |")
    return "\n".join(lines)


def _all_results(out: Path) -> list[dict]:
    """Every finished stage in OUT/results (this run's sizes and earlier runs'), by size and time."""
    rows = [json.loads(p.read_text()) for p in sorted((out / "results").glob("*.json"))]
    return sorted(rows, key=lambda r: (r["size"], r.get("finished", 0)))


def run(cfg: BenchScaleConfig) -> str:
    files = _inputs(cfg)
    for size in sorted(cfg.sizes):
        run_size(cfg, size, files)
        with atomic_path(cfg.out / "scale.md") as tmp:
            tmp.write_text(table(_all_results(cfg.out)) + "\n")
    if not cfg.keep_input:
        shutil.rmtree(cfg.out / "input", ignore_errors=True)
    return table(_all_results(cfg.out))
