"""`ecd bench sample`: `ecd embed` scenarios/s per model preset next to the store loader alone, and
SNE-Sampling's time and peak memory against the pool size.

Embedding: an untrained model of each preset (the rate does not depend on the weights) over the
store's split, shards written as `ecd embed` does; the loader alone iterates the same batches.
SNE: synthetic latents (a mixture of 64 Gaussian clusters in `dims` dimensions, float32, seeded)
stand in for a large store's; each pool size runs in a fresh subprocess (its peak RSS is its own)
with the full `sne_sample` (the t-SNE map, k-means with K centres, the nearest points); peak MB is
that process's peak RSS (VmHWM; without torch: the SNE path does not import it), and the growth above the
RSS it had with the latents in memory. `pca` picks the settings: `default` as `ecd sample` runs them (a
pool of more than `pca_above` points projected on `pca_dims` principal components first), `off` (never),
`both` (each pool both ways, so that the two times come from one run).
"""

from __future__ import annotations

import platform
import resource
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.bench import in_subprocess
from pipeline.util.stage_choices import PcaMode


@dataclass(frozen=True)
class Case:
    pool: int
    k: int
    dims: int
    seed: int
    pca: bool = True  # the default settings' PCA step (it applies above SneSettings.pca_above points)


def synthetic_latents(n: int, dims: int, seed: int) -> np.ndarray:
    """(n, dims) float32: 64 Gaussian clusters with random centres."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(0.0, 3.0, (64, dims)).astype(np.float32)
    return centres[rng.integers(0, 64, n)] + rng.normal(0.0, 1.0, (n, dims)).astype(np.float32)


def peak_rss_mb() -> float:
    """This process's peak resident memory [MB]: VmHWM on Linux (it belongs to the process image, so
    it starts afresh at exec), else ru_maxrss (which Linux carries over from a large parent)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_case(case: Case) -> dict:
    from pipeline.sample import SneSettings, sne_sample

    settings = SneSettings() if case.pca else SneSettings(pca_above=sys.maxsize)
    x = synthetic_latents(case.pool, case.dims, case.seed)
    base = peak_rss_mb()
    t0 = time.perf_counter()
    sne_sample(x, case.k, case.pool, case.seed, settings)
    seconds = time.perf_counter() - t0
    peak = peak_rss_mb()
    return {"pool": case.pool, "seconds": seconds, "peak_mb": peak, "above_input_mb": peak - base}  # RSS, MB


def embed_rates(store: Path, split: str, presets: tuple[str, ...], device: str) -> list[dict]:
    import torch

    from model.checkpoint import save_checkpoint
    from model.network import EasyChauffeur
    from model.tokens import TokenLayout
    from pipeline.embed import EmbedConfig
    from pipeline.embed import run as embed
    from pipeline.store.loader import ScenarioStore

    reader = ScenarioStore(store)
    n = len(reader.ids(split))
    t0 = time.perf_counter()
    for _ in reader.batches(split, 128, device=device):
        pass
    rows = [{"what": "store loader alone", "scenarios": n, "per_s": n / (time.perf_counter() - t0)}]
    for preset in presets:
        with tempfile.TemporaryDirectory() as tmp:
            ck = Path(tmp) / "ck"
            torch.manual_seed(0)
            save_checkpoint(ck, EasyChauffeur(preset, "bicycle"), TokenLayout.for_dynamics("bicycle"), {"policy": "il"})
            t0 = time.perf_counter()
            embed(EmbedConfig(store, ck, Path(tmp) / "emb", split, device=device))
            rows.append({"what": f"ecd embed, {preset}", "scenarios": n, "per_s": n / (time.perf_counter() - t0)})
    return rows


@dataclass(frozen=True)
class BenchSampleConfig:
    store: Path
    split: str = "train"
    presets: tuple[str, ...] = ("tiny", "paper")
    pools: tuple[int, ...] = (10_000, 100_000)
    k: int = 400
    dims: int = 256
    device: str = "cpu"
    pca: PcaMode = PcaMode.DEFAULT


PCA_RUNS = {PcaMode.DEFAULT: (True,), PcaMode.OFF: (False,), PcaMode.BOTH: (True, False)}  # Case.pca per pool


def pca_label(pca: bool, pool: int, dims: int) -> str:
    """What the PCA step does to a pool: `pca_dims` of `dims`, none (the default settings leave the pool
    as it is), or off."""
    from pipeline.sample import SneSettings, uses_pca

    s = SneSettings()
    if pca and uses_pca(pool, dims, s):
        return f"{s.pca_dims} of {dims} dims"
    return "none" if pca else "off"


def run(cfg: BenchSampleConfig) -> str:
    import torch

    from pipeline.ingest import ensure_store

    ensure_store(cfg.store)
    cpu = platform.processor() or platform.machine()
    lines = [f"ecd bench sample: {cfg.store} split={cfg.split}, device={cfg.device} ({cpu}, "
             f"{torch.get_num_threads()} torch threads)", "",
             "| what | scenarios | scenarios/s |", "|---|---|---|"]  # fmt: skip
    for r in embed_rates(cfg.store, cfg.split, cfg.presets, cfg.device):
        lines.append(f"| {r['what']} | {r['scenarios']:,} | {r['per_s']:,.0f} |")
    lines += ["", f"SNE-Sampling, K = {cfg.k}, synthetic {cfg.dims}-d latents:", "",
              "| pool M | PCA before t-SNE | seconds | peak MB | MB above the latents |",
              "|---|---|---|---|---|"]  # fmt: skip
    for m in cfg.pools:
        for pca in PCA_RUNS[cfg.pca]:
            r = in_subprocess("pipeline.bench.sample_bench", Case(m, cfg.k, cfg.dims, 0, pca))
            lines.append(f"| {m:,} | {pca_label(pca, m, cfg.dims)} | {r['seconds']:,.1f} | {r['peak_mb']:,.0f} "
                         f"| {r['above_input_mb']:,.0f} |")  # fmt: skip
    return "\n".join(lines)
