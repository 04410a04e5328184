"""`ecd bench ingest`: ingest and loader throughput on a real WOMD record replicated N times."""

from __future__ import annotations

import dataclasses
import os
import platform
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.store.ingest import IngestConfig
from pipeline.store.ingest import run as ingest_split
from pipeline.store.loader import ScenarioStore
from pipeline.util.errors import InputError
from pipeline.womd.features import WomdScenario, decode_scenario, encode_scenario, fallback_scenario_id
from pipeline.womd.tfrecord import TFRecordWriter, iter_records


def moved(s: WomdScenario, theta: float, dx: float, dy: float) -> WomdScenario:
    """The same scenario rotated by theta [rad] about the origin and shifted by (dx, dy) [m].

    Only valid entries move (padding keeps its values, as in real files), so copies are as
    distinct to the compressor as different scenarios while every value stays realistic.
    """
    c, sn = np.float32(np.cos(theta)), np.float32(np.sin(theta))

    def rot(x, y, valid, shift=True):
        xr = np.where(valid, c * x - sn * y + (dx if shift else 0), x).astype(np.float32)
        yr = np.where(valid, sn * x + c * y + (dy if shift else 0), y).astype(np.float32)
        return xr, yr

    tracks = dict(s.tracks)
    tracks["x"], tracks["y"] = rot(s.tracks["x"], s.tracks["y"], s.valid)
    tracks["velocity_x"], tracks["velocity_y"] = rot(s.tracks["velocity_x"], s.tracks["velocity_y"], s.valid, False)
    for name in ("bbox_yaw", "vel_yaw"):
        tracks[name] = np.where(s.valid, s.tracks[name] + np.float32(theta), s.tracks[name]).astype(np.float32)
    rg_xyz, rg_dir = s.rg_xyz.copy(), s.rg_dir.copy()
    rg_xyz[:, 0], rg_xyz[:, 1] = rot(s.rg_xyz[:, 0], s.rg_xyz[:, 1], s.rg_valid)
    rg_dir[:, 0], rg_dir[:, 1] = rot(s.rg_dir[:, 0], s.rg_dir[:, 1], s.rg_valid, False)
    tl = None
    if s.tl is not None:
        tl = dict(s.tl)
        tl["x"], tl["y"] = rot(s.tl["x"], s.tl["y"], s.tl["valid"] == 1)
    return dataclasses.replace(s, tracks=tracks, rg_xyz=rg_xyz, rg_dir=rg_dir, tl=tl)


def replicate(source: Path, records: int, out: Path, seed: int = 0) -> Path:
    """Write `records` copies of the first record of `source`, each with its own scenario id and
    a random pose (`moved`), so that the store size is not flattered by identical rows."""
    if not source.is_file():
        raise InputError(f"{source}: benchmark source not found (pass --source)")
    first = next(iter(iter_records(source)), None)
    if first is None:
        raise InputError(f"{source}: no records")
    base = decode_scenario(first[1], fallback_scenario_id(source, 0))
    rng = np.random.default_rng(seed)
    with TFRecordWriter(out) as w:
        for k in range(records):
            theta, dx, dy = rng.uniform(-np.pi, np.pi), *rng.uniform(-5000, 5000, 2)
            copy = moved(base, theta, dx, dy)
            w.write(encode_scenario(dataclasses.replace(copy, scenario_id=f"{base.scenario_id}-{k:05d}")))
    return out


def run_bench(source: Path, records: int, worker_counts: list[int], batch: int, device: str, passes: int = 5) -> str:
    """Run the benchmark and return a Markdown report."""
    lines = [
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"torch {torch.__version__}; loader device {device}",
        f"input: {records} copies of {source.name}",
        "",
        "| stage | workers | scenarios | seconds | scenarios/s | scenarios/s/core | store / TFRecord bytes |",
        "|---|---|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory(prefix="ecd-bench-") as tmp:
        tfrecord = replicate(source, records, Path(tmp) / "bench.tfrecord")
        input_bytes = tfrecord.stat().st_size
        store = None
        for workers in worker_counts:
            store = Path(tmp) / f"store-w{workers}"
            cfg = IngestConfig(sources=(str(tfrecord),), out=store, records_per_shard=16)
            t0 = time.perf_counter()
            result = ingest_split(cfg, workers=workers)
            dt = time.perf_counter() - t0
            rate = result.num_scenarios / dt
            lines.append(
                f"| ingest | {workers} | {result.num_scenarios} | {dt:.2f} | {rate:.1f} | {rate / workers:.1f} | "
                f"{result.store_bytes / input_bytes:.3f} |"
            )
        assert store is not None
        ids = ScenarioStore(store).ids("train")
        for label, shuffle in (("load (store order)", False), ("load (shuffled)", True)):
            rates = []
            for rep in range(passes):
                reader = ScenarioStore(store)  # cold cache: every pass reads and decodes the shards again
                t0 = time.perf_counter()
                n = 0
                for scenario in reader.batches("train", batch, device=device, ids=ids, shuffle=shuffle, seed=rep):
                    n += scenario.batch_size
                if device == "cuda":
                    torch.cuda.synchronize()
                rates.append(n / (time.perf_counter() - t0))
            rate = float(np.median(rates))
            lines.append(
                f"| {label}, batch {batch} (median of {passes} passes) | 2 threads | {n} | {n / rate:.2f} | "
                f"{rate:.1f} | {rate / 2:.1f} | |"
            )
    return "\n".join(lines)


DEFAULT_SOURCE = Path("../shared/data/womd/motion_data_one_example.tfrecord")


@dataclass(frozen=True)
class BenchIngestConfig:
    source: Path = DEFAULT_SOURCE  # a one-record WOMD TFRecord to replicate
    records: int = 200
    workers: tuple[int, ...] = (1, 2)  # worker counts to time
    batch: int = 32  # loader batch size
    device: str = "cpu"  # loader target device


def run(cfg: BenchIngestConfig) -> str:
    """The benchmark's Markdown table."""
    return run_bench(cfg.source, cfg.records, list(cfg.workers), cfg.batch, cfg.device)
