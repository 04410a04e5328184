"""`ecd bench model`: tokeniser throughput (online, offline) and IL training throughput per preset.

- online: `observe` on simulator states of B scenarios (tokens for every scenario of the batch,
  one call per step), scenario-steps/s;
- offline: `ecd tokenise` of a split into a temporary directory (replay, tokens, Parquet writes),
  scenario-steps (rows) per second;
- training: forward + backward + Adam step of the IL model on tokenised samples (with the
  per-batch compaction of padding slots), samples/s per preset and batch size; inference too.
"""

from __future__ import annotations

import platform
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from model.network import EasyChauffeur, compact
from model.tokens import TokenLayout, observe
from pipeline.ingest import ensure_store
from pipeline.store.loader import ScenarioStore
from pipeline.tokenise import TokeniseConfig
from pipeline.tokenise import run as tokenise
from pipeline.tokens.shards import load_shards
from sim.batching import tile
from sim.choices import Dynamics
from sim.config import SimConfig
from sim.env import Simulator


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run_bench(store: Path, split: str, batch: int, presets: list[str], train_batches: list[int], device: str) -> str:
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    reader = ScenarioStore(store)
    sc = tile(reader.load(split, reader.ids(split)), batch).to(device)
    sim = Simulator(sc, SimConfig(dynamics=Dynamics.DELTA))
    state = sim.reset()
    layout = TokenLayout.for_dynamics(Dynamics.BICYCLE)
    observe(sim, state, layout)

    def online():
        observe(sim, state, layout)
        sync()

    t_online = _best(online, 5)
    lines = [
        f"ecd bench model: {store} split={split}, device={device} ({platform.machine()}, "
        f"{torch.get_num_threads()} torch threads)",
        "",
        "| stage | batch | per second | unit |",
        "|---|---|---|---|",
        f"| tokenise online (observe) | {batch} scenarios | {batch / t_online:,.0f} | scenario-steps |",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        man = tokenise(TokeniseConfig(store, split, Dynamics.BICYCLE, out=Path(tmp) / "tok", device=device))
        t_offline = time.perf_counter() - t0
        rate = man["total_rows"] / t_offline
        lines.append(f"| tokenise offline (ecd tokenise) | 32 scenarios | {rate:,.0f} | scenario-steps |")
        data = load_shards(Path(tmp) / "tok")
    for preset in presets:
        torch.manual_seed(0)
        model = EasyChauffeur(preset, Dynamics.BICYCLE).to(device)
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        for bs in train_batches:
            idx = torch.randint(0, data.tokens.shape[0], (bs,))
            values, mask = compact(data.tokens[idx], data.mask[idx], layout)
            values, mask, target = values.to(device), mask.to(device), data.action[idx].to(device)

            def step(values=values, mask=mask, target=target, model=model, opt=opt):
                loss = (model(values, mask) - target).abs().sum(-1).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sync()

            step()
            t = _best(step, 3)
            model.eval()

            def infer(values=values, mask=mask, model=model):
                with torch.no_grad():
                    model(values, mask)
                sync()

            t_inf = _best(infer, 3)
            model.train()
            mem = f", peak {torch.cuda.max_memory_allocated() / 2**20:,.0f} MB" if device == "cuda" else ""
            lines.append(
                f"| train {preset} ({values.shape[1]} tokens after compaction{mem}) | {bs} | {bs / t:,.0f} | samples |"
            )
            lines.append(f"| inference {preset} | {bs} | {bs / t_inf:,.0f} | samples |")
    return "\n".join(lines)


@dataclass(frozen=True)
class BenchModelConfig:
    store: Path
    split: str = "train"  # split to tokenise and train on
    batch: int = 256  # scenarios for the online tokeniser
    presets: tuple[str, ...] = ("tiny", "paper")
    train_batches: tuple[int, ...] = (256, 1024)
    device: str = "cpu"

    def __post_init__(self) -> None:
        from model.network import PRESETS
        from pipeline.util.input_error import InputError

        bad = [p for p in self.presets if p not in PRESETS]
        if bad or not self.presets:
            raise InputError(f"--preset: unknown preset {bad[0] if bad else ''!r}; expected {', '.join(PRESETS)}")


def run(cfg: BenchModelConfig) -> str:
    """The benchmark's Markdown table (the default store is ingested from the embedded data first)."""
    ensure_store(cfg.store)
    return run_bench(cfg.store, cfg.split, cfg.batch, list(cfg.presets), list(cfg.train_batches), cfg.device)
