"""`ecd bench sim`: closed-loop simulator throughput (scenario-steps/s) and peak memory.

Each configuration runs in a fresh subprocess (so peak RSS belongs to it alone): it loads
scenarios from a store, tiles them to batch size B, fits object slots to a fixed count (padding,
or keeping the SDC and the objects nearest to it), warms up,
then times reset + 80 steps of the bicycle expert with every SDC metric computed each step
(episodes do not end at arrival, so every scenario takes all 80 steps).
"""

from __future__ import annotations

import platform
import resource
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from pipeline.bench import in_subprocess
from pipeline.ingest import ensure_store


@dataclass(frozen=True)
class Case:
    store: str
    split: str
    batch: int
    agents: str
    slots: int
    edge_cache: int
    device: str
    repeats: int = 2
    idm: str = "waymax"  # reactive agents' conventions (sim/idm.py IdmMode)


def _peak_mb(device: str) -> float:
    if device == "cuda":
        return torch.cuda.max_memory_allocated() / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def run_case(case: Case) -> dict:
    from pipeline.store.loader import ScenarioStore
    from sim.batching import fit_objects, tile
    from sim.closed_loop import rollout
    from sim.config import SimConfig
    from sim.env import Simulator
    from sim.planners import ExpertPlanner

    store = ScenarioStore(case.store)
    base = store.load(case.split, store.ids(case.split))
    base_rss = _peak_mb("cpu")
    sc = fit_objects(tile(base, case.batch), case.slots).to(case.device)
    from sim.idm import IdmParams

    cfg = SimConfig(agents=case.agents, idm=IdmParams.for_mode(case.idm), end_on_arrival=False,
                    edge_cache_size=case.edge_cache)  # fmt: skip
    sync = torch.cuda.synchronize if case.device == "cuda" else (lambda: None)
    if case.device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    sim = Simulator(sc, cfg)
    state = sim.reset()
    sync()
    setup = time.perf_counter() - t0
    for _ in range(3):  # warm-up
        state, _ = sim.step(state, sim.expert_action(state))
    best = float("inf")
    for _ in range(case.repeats):
        sync()
        t0 = time.perf_counter()
        r = rollout(sim, ExpertPlanner(sim.config.dynamics))
        sync()
        best = min(best, time.perf_counter() - t0)
    steps = int(r.steps["active"].sum())
    rg = base.roadgraph.valid.sum(1).float().mean().item()
    return {
        **asdict(case),
        "scenario_steps_per_s": steps / best,
        "object_steps_per_s": steps * case.slots / best,
        "step_ms": 1000 * best / r.steps["active"].shape[1],
        "setup_s": setup,
        "peak_mb": _peak_mb(case.device) - (0 if case.device == "cuda" else base_rss),
        "mean_roadgraph_points": rg,
        "threads": torch.get_num_threads(),
    }


def run_bench(
    store: Path,
    split: str,
    batches: list[int],
    agents: list[str],
    slots: list[int],
    edge_caches: list[int],
    device: str,
    idm: str = "waymax",
) -> str:
    rows = []
    for a in agents:
        for s in slots:
            for k in edge_caches:
                for b in batches:
                    rows.append(
                        in_subprocess("pipeline.bench.sim_bench", Case(str(store), split, b, a, s, k, device, idm=idm))
                    )
    cpu = platform.processor() or platform.machine()
    lines = [
        f"ecd bench sim: {store} split={split}, device={device} ({cpu}, {rows[0]['threads']} torch threads)",
        "bicycle expert, all SDC metrics every step, 80 steps per episode, best of 2 rollouts",
        "",
        "| agents | slots | edge cache | B | scenario-steps/s | object-steps/s | ms/step | setup s | peak MB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    label = lambda agents: f"{agents} ({idm} IDM)" if agents == "reactive" else agents  # noqa: E731
    for r in rows:
        lines.append(
            f"| {label(r['agents'])} | {r['slots']} | {r['edge_cache']} | {r['batch']} | "
            f"{r['scenario_steps_per_s']:,.0f} | "
            f"{r['object_steps_per_s']:,.0f} | {r['step_ms']:.1f} | {r['setup_s']:.2f} | {r['peak_mb']:,.0f} |"
        )
    lines.append("")
    lines.append(f"mean roadgraph points per scenario: {rows[0]['mean_roadgraph_points']:,.0f}")
    return "\n".join(lines)


@dataclass(frozen=True)
class BenchSimConfig:
    store: Path
    split: str = "train"  # its scenarios are tiled to each batch size
    batches: tuple[int, ...] = (16, 64, 256, 1024)
    agents: tuple[str, ...] = ("log", "reactive")
    slots: tuple[int, ...] = (128,)  # object slots (padded or fitted)
    edge_caches: tuple[int, ...] = field(default=(512,))  # road-edge cache points per scenario
    device: str = "cpu"
    idm: str = "waymax"  # reactive agents' conventions


def run(cfg: BenchSimConfig) -> str:
    """The benchmark's Markdown table (the default store is ingested from the embedded data first)."""
    ensure_store(cfg.store)
    return run_bench(cfg.store, cfg.split, list(cfg.batches), list(cfg.agents), list(cfg.slots),
                     list(cfg.edge_caches), cfg.device, str(cfg.idm))  # fmt: skip
