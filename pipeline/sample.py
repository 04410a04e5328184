"""`ecd sample`: subset manifests of training scenarios.

`random`: K ids drawn uniformly without replacement, a pure function of (the split's ids, K, seed).
The manifest is JSON: {"method", "k", "seed", "store", "split", "ids"} and is read by
`ecd tokenise --subset` and `ecd train --subset`. (SNE-Sampling, which needs encoder embeddings,
is the next stage: SPEC §6.)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.store.loader import ScenarioStore, store_hash
from pipeline.util.atomic import write_json_atomic
from pipeline.util.choices import Method
from pipeline.util.errors import InputError


@dataclass(frozen=True)
class SampleConfig:
    store: Path
    out: Path  # the subset manifest (JSON)
    method: Method = Method.RANDOM
    k: int = 400
    split: str = "train"
    seed: int = 0


def random_subset(ids: list[str], k: int, seed: int) -> list[str]:
    """K of the ids, uniformly without replacement, in store order."""
    if not 1 <= k <= len(ids):
        raise InputError(f"--k must be in 1..{len(ids)} (the split has {len(ids)} scenarios), got {k}")
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(len(ids), size=k, replace=False))
    return [ids[i] for i in chosen]


def run(cfg: SampleConfig) -> dict:
    """Write the subset manifest; returns it."""
    ids = ScenarioStore(cfg.store).ids(cfg.split)
    manifest = {
        "method": str(cfg.method), "k": cfg.k, "seed": cfg.seed, "store": str(cfg.store), "split": cfg.split,
        "store_manifest_sha256": store_hash(cfg.store), "ids": random_subset(ids, cfg.k, cfg.seed),
    }  # fmt: skip
    write_json_atomic(Path(cfg.out), manifest)
    return manifest


def report(cfg: SampleConfig, manifest: dict) -> str:
    return f"wrote {cfg.out}: {len(manifest['ids'])} of split {cfg.split!r} ({cfg.method}, seed {cfg.seed})"
