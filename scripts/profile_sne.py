"""Where SNE-Sampling's time goes: each phase of `pipeline.sample.sne_sample` timed on its own, on the
synthetic latents of `ecd bench sample` (docs/benchmarks.md).

Usage: PYTHONPATH=. .venv/bin/python scripts/profile_sne.py POOL on|off   (PCA before t-SNE or not)
"""

from __future__ import annotations

import sys
import time

import numpy as np
from openTSNE import TSNE, affinity, initialization

from pipeline.bench.sample_bench import synthetic_latents
from pipeline.sample import SneSettings, kmeans_centres, nearest_unique, principal_components


def main(pool: int, pca: bool, k: int = 400, seed: int = 0) -> None:
    s = SneSettings()
    x = synthetic_latents(pool, 256, seed).astype(np.float64)
    phases: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t0
        phases[name] = time.perf_counter() - t0
        t0 = time.perf_counter()

    if pca:
        x = principal_components(x, s.pca_dims)
    lap("PCA")
    aff = affinity.PerplexityBasedNN(x, perplexity=s.perplexity, n_jobs=1, random_state=seed)
    lap("neighbours and affinities (1 thread)")
    init = initialization.pca(x, random_state=seed)
    lap("initialisation")
    tsne = TSNE(n_components=2, early_exaggeration_iter=s.early_exaggeration_iter, n_iter=s.n_iter,
                negative_gradient_method="fft", n_jobs=-1, random_state=seed)  # fmt: skip
    coords = np.asarray(tsne.fit(affinities=aff, initialization=init))
    lap("t-SNE gradient iterations (all cores)")
    centres, _ = kmeans_centres(coords, k, seed, s.kmeans_n_init)
    lap(f"k-means, K = {k}, {s.kmeans_n_init} restarts")
    nearest_unique(coords, centres, s.candidates)
    lap("nearest unique points")
    total = sum(phases.values())
    print(f"pool {pool:,}, PCA {'on' if pca else 'off'}: {total:.1f} s")
    for name, seconds in phases.items():
        print(f"  {name}: {seconds:.1f} s ({100 * seconds / total:.0f} %)")


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2] == "on")
