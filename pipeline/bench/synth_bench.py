"""`ecd bench synth`: scenarios per second end to end, file size per scenario, time per stage."""

from __future__ import annotations

import os
import platform
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.synth.demand import build_demand
from pipeline.synth.generate import SynthConfig, duration_s, network_seed, synth
from pipeline.synth.networks import FAMILIES, build_network
from pipeline.synth.roadgraph import build_roadgraph, signal_lanes
from pipeline.synth.scenarios import cut_scenarios
from pipeline.synth.sumo import sumo_binary
from pipeline.synth.traffic import SimulationConfig, simulate
from pipeline.womd.features import encode_scenario

STAGES = ("network", "demand", "roadgraph", "simulation", "cut + gate", "encode")


def stage_times(family: str, seed: int, cfg: SynthConfig, work: Path) -> tuple[list[float], int, int]:
    """Seconds per stage for one run of `family`, scenarios made, and SUMO objects simulated."""
    marks = [time.perf_counter()]
    net = build_network(family, seed, work)
    marks.append(time.perf_counter())
    windows = cfg.split_windows(cfg.train)
    demand = build_demand(net, seed, duration_s(windows), work)
    marks.append(time.perf_counter())
    rg = build_roadgraph(net.net_path, highway=net.highway)
    lanes = signal_lanes(net.net_path)
    marks.append(time.perf_counter())
    sim = SimulationConfig(duration_s=duration_s(windows), seed=seed % 2**31)
    log = simulate(net.net_path, demand.route_files, demand.additional_files, lanes, sim, sumo_binary("sumo"))
    marks.append(time.perf_counter())
    cut = cut_scenarios(log, rg, family=family, split="train", run=0, seed=seed, cfg=windows)
    marks.append(time.perf_counter())
    for s in cut.scenarios:
        encode_scenario(s)
    marks.append(time.perf_counter())
    return list(np.diff(marks)), len(cut.scenarios), len(log.ids)


def run_bench(scenarios: int, worker_counts: list[int]) -> str:
    lines = [
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "",
        "| workers | scenarios (train + val) | seconds | scenarios/s | bytes/scenario (TFRecord) |",
        "|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory(prefix="ecd-bench-synth-") as tmp:
        for workers in worker_counts:
            out = Path(tmp) / f"w{workers}"
            cfg = SynthConfig(out=out, train=scenarios, val=max(1, scenarios // 4))
            t0 = time.perf_counter()
            summary = synth(cfg, workers=workers)
            dt = time.perf_counter() - t0
            n = sum(s["scenarios"] for s in summary["splits"].values())
            size = sum(s["bytes"] for s in summary["splits"].values()) / n
            lines.append(f"| {workers} | {n} | {dt:.1f} | {n / dt:.1f} | {size / 1e3:.0f} kB |")
        lines += ["", "| family | " + " | ".join(STAGES) + " | scenarios | SUMO objects |", "|---" * 9 + "|"]
        cfg = SynthConfig(out=Path(tmp) / "stages")
        for family in FAMILIES:
            times, made, objects = stage_times(family, network_seed(0, "train", 0), cfg, Path(tmp) / family)
            lines.append(f"| {family} | " + " | ".join(f"{t:.2f} s" for t in times) + f" | {made} | {objects} |")
    return "\n".join(lines)


@dataclass(frozen=True)
class BenchSynthConfig:
    scenarios: int = 64  # training scenarios per timed run (val: a quarter)
    workers: tuple[int, ...] = (1, 2)  # worker counts to time


def run(cfg: BenchSynthConfig) -> str:
    """The benchmark's Markdown table."""
    return run_bench(cfg.scenarios, list(cfg.workers))
