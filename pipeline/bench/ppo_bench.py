"""`ecd bench ppo`: PPO end to end (rollout + update) in env-steps/s, next to the bare simulator.

Each N runs in a fresh subprocess (peak memory belongs to it alone). In it:
- `ecd bench sim`'s measurement at the same N (log replay, the closed-loop expert, 128 object
  slots, every SDC metric), for the ratio of what the policy and the update cost;
- a PPO run of each preset (tiny, fast: 20 steps per env per iteration, minibatches of 1,280;
  the critic, epochs and minibatch size of the preset's training recipe unless given; the model
  from --init, or an untrained one of the preset's size) on the store's split as the bank,
  `iterations` iterations without validation; the first is a warm-up and is not counted. The
  rates are the run's own iterations.csv columns (rollout, update, end to end), and the wall
  time of 16 M env-steps (the paper's budget for K = 400) at the end-to-end rate.
Peak memory: max RSS of the PPO run above the process before it (CPU; the simulator alone is
measured after it) or torch's peak allocation (CUDA); the growth per added env is the slope
between consecutive N.

A second table counts memory as a function of the object slots A (scenarios fitted to A slots), in
exact tensor bytes rather than RSS: per scenario of the bank, and per env (its slot's rows in the
simulator, its state, its rollout buffer); everything but the buffer grows linearly with A.
"""

from __future__ import annotations

import csv
import platform
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from pipeline.bench import in_subprocess
from pipeline.ingest import ensure_store


@dataclass(frozen=True)
class Case:
    store: str
    split: str
    envs: int
    preset: str
    agents: str
    device: str
    iterations: int
    init: str | None = None
    critic: str | None = None  # None: the preset's
    epochs: int | None = None
    minibatch_size: int | None = None


def run_case(case: Case) -> dict:
    from model.checkpoint import save_checkpoint
    from model.network import EasyChauffeur
    from model.tokens import TokenLayout
    from pipeline.bench.sim_bench import Case as SimCase
    from pipeline.bench.sim_bench import _peak_mb
    from pipeline.bench.sim_bench import run_case as sim_case
    from pipeline.train_ppo import run as train
    from pipeline.training.ppo_config import PRESETS, PPOControl, preset_config

    with tempfile.TemporaryDirectory() as tmp:
        init = Path(case.init) if case.init else Path(tmp) / "init"
        if not case.init:
            torch.manual_seed(0)
            model = EasyChauffeur(case.preset, "bicycle")
            save_checkpoint(init, model, TokenLayout.for_dynamics("bicycle"), {"policy": "il"})
        total = case.iterations * case.envs * PRESETS[case.preset]["rollout_steps"]
        cfg = preset_config(case.preset, num_envs=case.envs, val_every=0, train_agents=case.agents,
                            checkpoint_every=10**6, total_steps=total, critic=case.critic, epochs=case.epochs,
                            minibatch_size=case.minibatch_size)  # fmt: skip
        base = _peak_mb("cpu")
        if case.device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        out = Path(tmp) / "run"
        train(cfg, PPOControl(Path(case.store), out, init, split=case.split, device=case.device))
        rows = list(csv.DictReader((out / "iterations.csv").open()))[1:]  # the first is a warm-up
        peak = _peak_mb(case.device) - (0 if case.device == "cuda" else base)
    sim = sim_case(SimCase(case.store, case.split, case.envs, case.agents, 128, 512, case.device, repeats=1))  # after:
    # its own peak would hide PPO's (max RSS only grows)
    mean = lambda k: len(rows) / sum(1.0 / float(r[k]) for r in rows)  # noqa: E731  (harmonic: time-weighted)
    return {**asdict(case), "sim_steps_per_s": sim["scenario_steps_per_s"], "rollout_steps_per_s": mean("sps_rollout"),
            "update_steps_per_s": mean("sps_update"), "steps_per_s": mean("sps"),
            "rollout_steps": cfg.rollout_steps, "minibatch": cfg.minibatch_size, "peak_mb": peak,
            "critic": str(cfg.critic), "epochs": cfg.epochs, "updates": float(rows[-1]["updates"]),
            "threads": torch.get_num_threads()}  # fmt: skip


def slot_bytes(store: str, split: str, slots: int, preset: str) -> dict:
    """Bytes at `slots` object slots: per bank scenario, and per env its simulator rows, state, rollout buffer."""
    from model.tokens import TokenLayout
    from pipeline.store.loader import ScenarioStore
    from pipeline.training.memory import rollout_buffer_bytes
    from pipeline.training.ppo_config import PRESETS
    from sim.bank import ScenarioBank
    from sim.batching import fit_objects
    from sim.config import SimConfig
    from sim.tree import tree_leaves

    reader = ScenarioStore(store)
    bank = ScenarioBank(fit_objects(reader.load(split, reader.ids(split)[:8]), slots), SimConfig())
    state = bank.simulator(torch.zeros(1, dtype=torch.long)).reset()
    tokens = TokenLayout.for_dynamics("bicycle").num_tokens
    buffer = rollout_buffer_bytes(PRESETS[preset]["rollout_steps"], tokens)  # as pipeline/training/memory.py counts it
    rows = bank.bytes_per_scenario()  # a slot holds one scenario's rows, as the bank does per scenario
    return {
        "slots": slots,
        "rows": rows,
        "state": sum(t.element_size() * t.numel() for t in tree_leaves(state)),
        "buffer": buffer,
    }


@dataclass(frozen=True)
class BenchPPOConfig:
    store: Path
    split: str = "train"  # the bank (its scenarios cycle through the slots)
    envs: tuple[int, ...] = (64, 256, 1024)
    presets: tuple[str, ...] = ("tiny", "fast")
    agents: str = "log"
    device: str = "cpu"
    iterations: int = 4  # per N, the first a warm-up
    init: Path | None = None  # an IL checkpoint (default: an untrained model of the preset's size)
    slots: tuple[int, ...] = (32, 64, 128, 256)  # object slots of the memory-per-env table
    critic: str | None = None  # the value's encoder (None: each preset's default)
    epochs: int | None = None  # passes over each rollout (None: the preset's)
    minibatch_size: int | None = None  # None: the preset's


PAPER_BUDGET = 16_000_000  # env-steps the paper trains PPO for at K = 400


def run(cfg: BenchPPOConfig) -> str:
    """The benchmark's Markdown table."""
    ensure_store(cfg.store)
    init = str(cfg.init) if cfg.init else None
    cases = [Case(str(cfg.store), cfg.split, n, p, cfg.agents, cfg.device, cfg.iterations, init, cfg.critic,
                  cfg.epochs, cfg.minibatch_size) for p in cfg.presets for n in cfg.envs]  # fmt: skip
    rows = [in_subprocess("pipeline.bench.ppo_bench", case) for case in cases]
    cpu = platform.processor() or platform.machine()
    r0 = rows[0]
    lines = [
        f"ecd bench ppo: {cfg.store} split={cfg.split}, {cfg.agents} agents, {r0['rollout_steps']} steps per env per "
        f"iteration, device={cfg.device} ({cpu}, {r0['threads']} torch threads); {cfg.iterations - 1} timed "
        "iterations per row",
        "",
        "| preset | critic | epochs x minibatches (of at most) | N envs | sim alone steps/s | PPO rollout steps/s "
        "| PPO update steps/s | PPO end to end steps/s | end to end / sim | 16 M env-steps | peak MB "
        "| MB per added env |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(rows):
        prev = rows[i - 1] if i and rows[i - 1]["preset"] == r["preset"] else None
        slope = f"{(r['peak_mb'] - prev['peak_mb']) / (r['envs'] - prev['envs']):.2f}" if prev else ""
        per_epoch = round(r["updates"] / r["epochs"])
        lines.append(
            f"| {r['preset']} | {r['critic']} | {r['epochs']} x {per_epoch} ({r['minibatch']:,}) | {r['envs']} "
            f"| {r['sim_steps_per_s']:,.0f} | {r['rollout_steps_per_s']:,.0f} | {r['update_steps_per_s']:,.0f} "
            f"| {r['steps_per_s']:,.0f} | {r['steps_per_s'] / r['sim_steps_per_s']:.2f} "
            f"| {PAPER_BUDGET / r['steps_per_s'] / 3600:.2f} h | {r['peak_mb']:,.0f} | {slope} |"
        )
    lines += [
        "",
        f"Memory by object slots A (exact tensor bytes, {cfg.presets[0]}'s rollout): per scenario of the bank (K of "
        "them), and per env (its slot's scenario rows, its state, its rollout buffer):",
        "",
        "| object slots A | scenario rows KB (bank and env) | env: state KB | env: rollout buffer KB | MB per env |",
        "|---|---|---|---|---|",
    ]
    for a in cfg.slots:
        b = slot_bytes(str(cfg.store), cfg.split, a, cfg.presets[0])
        per_env = b["rows"] + b["state"] + b["buffer"]
        lines.append(f"| {a} | {b['rows'] / 1024:,.0f} | {b['state'] / 1024:,.0f} | "
                     f"{b['buffer'] / 1024:,.0f} | {per_env / 2**20:.2f} |")  # fmt: skip
    return "\n".join(lines)
