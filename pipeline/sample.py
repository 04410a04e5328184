"""`ecd sample`: subset manifests of training scenarios.

`random`: K ids drawn uniformly without replacement, a pure function of (the split's ids, K, seed).
The manifest is JSON: {"method", "k", "seed", "store", "split", "ids"} and is read by
`ecd tokenise --subset` and `ecd train --subset`. (SNE-Sampling, which needs encoder embeddings,
is the next stage: SPEC §6.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.atomic import write_json_atomic
from pipeline.errors import InputError
from pipeline.evaluate import store_hash
from pipeline.loader import ScenarioStore

METHODS = ("random",)


def random_subset(ids: list[str], k: int, seed: int) -> list[str]:
    """K of the ids, uniformly without replacement, in store order."""
    if not 1 <= k <= len(ids):
        raise InputError(f"--k must be in 1..{len(ids)} (the split has {len(ids)} scenarios), got {k}")
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(len(ids), size=k, replace=False))
    return [ids[i] for i in chosen]


def write_subset(store: Path, split: str, method: str, k: int, seed: int, out: Path) -> dict:
    if method not in METHODS:
        raise InputError(f"unknown sampling method {method!r}; this version has: {', '.join(METHODS)}")
    ids = ScenarioStore(store).ids(split)
    manifest = {
        "method": method, "k": k, "seed": seed, "store": str(store), "split": split,
        "store_manifest_sha256": store_hash(store), "ids": random_subset(ids, k, seed),
    }  # fmt: skip
    write_json_atomic(Path(out), manifest)
    return manifest
