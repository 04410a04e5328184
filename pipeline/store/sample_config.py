"""`ecd sample`'s configuration (`SampleConfig`, with SNE-Sampling's `SneSettings`). No numpy or
torch here: the CLI builds its options from these fields (pipeline/util/config_cli.py);
pipeline/sample.py draws the subset manifest."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.util.defaults import DEFAULT_STORE
from pipeline.util.stage_choices import Method
from sim.option_field import opt

DEFAULT_POOL = 20_000
SNE = "SNE-Sampling (--method sne)"


@dataclass(frozen=True)
class SneSettings:
    """t-SNE and k-means settings (openTSNE and scikit-learn parameter names where they exist)."""

    perplexity: float = opt(30.0, "t-SNE perplexity.", min=1.0, panel=SNE)
    early_exaggeration_iter: int = opt(250, "t-SNE early exaggeration iterations.", min=0, panel=SNE)
    n_iter: int = opt(500, "t-SNE iterations after the early exaggeration phase.", min=1, panel=SNE)
    initialization: str = opt("pca", "t-SNE initialisation: pca or random.", panel=SNE)
    kmeans_n_init: int = opt(4, "k-means restarts.", min=1, panel=SNE)
    candidates: int = opt(16, "Nearest points considered per centre before the fallback.", min=1, panel=SNE)
    n_jobs: int = opt(-1, "t-SNE gradient threads (-1: all cores); the result does not depend on it.", panel=SNE)
    # pools smaller than this use Barnes-Hut gradients on one thread: FFT's interpolation grid
    # costs ~20 s per map however few the points (BH: < 1 s for 200), and BH on several threads
    # would make the map depend on the thread count
    bh_below: int = opt(256, "Pools smaller than this use Barnes-Hut gradients on one thread.", min=0, panel=SNE)
    # pools of more points than pca_above are projected on their first pca_dims principal components before the
    # neighbour search, which runs on one thread and took most of the time at 100 K points (docs/benchmarks.md)
    pca_dims: int = opt(50, "Principal components the latents of large pools are projected on.", min=1, panel=SNE)
    pca_above: int = opt(DEFAULT_POOL, "Pools of more points than this are projected first.", min=0, panel=SNE)


@dataclass(frozen=True)
class SampleConfig:
    store: Path = opt(help="Scenario store.", cli_default=DEFAULT_STORE)
    out: Path = opt(help="Subset manifest to write (JSON).", cli_default=Path("runs/subset.json"))
    method: Method = opt(Method.RANDOM, "Sampling method: random or sne.")
    k: int = opt(400, "Scenarios to choose.", min=1)
    split: str = opt("train", "Split: train, val or test.")
    seed: int = opt(0, "Seed (pool, t-SNE, k-means; random: the draw).")
    embeddings: Path | None = opt(None, "sne: `ecd embed` output.")
    pool: int | None = opt(None, "sne: pool size M (default min(N, 20,000)).", min=1)
    sne: SneSettings = opt(factory=SneSettings)
    # held-out sets disjoint from K
    exclude: Path | None = opt(None, "A subset manifest whose scenarios are not drawn (a held-out set).")
