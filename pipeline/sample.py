"""`ecd sample`: subset manifests of K training scenarios (read by `--subset` of tokenise, train, eval).

`random`: K ids drawn uniformly without replacement, a pure function of (the split's ids, K, seed).

`sne` (SNE-Sampling, SPEC §6): from the encoder latents of `ecd embed`,
1. a random pool φ of M scenarios (default min(N, 20,000)), drawn with the seed;
2. t-SNE of the pool's latents to 2-D (openTSNE: FFT-accelerated gradients, PCA initialisation,
   perplexity and iterations as options, all cores, seeded); a pool of more than `pca_above`
   points (20,000: the default pool and smaller keep their maps) is first projected on its first
   `pca_dims` (50) principal components, so that the neighbour search costs less (issue 29);
3. k-means with K centres on the 2-D map (scikit-learn, seeded);
4. for each centre the nearest real point, without duplicates: (centre, point) pairs are taken in
   increasing distance among each centre's nearest candidates, a centre whose candidates are all
   taken gets the nearest point still free.
Both methods are pure functions of (embeddings, K, M, seed) and the settings: the same inputs give
the same manifest in any process (tested).

`--exclude M` leaves the ids of manifest M out of both (a held-out set disjoint from a K).

    MANIFEST.json   {"method", "k", "seed", "store", "split", "store_manifest_sha256", "ids", ...};
                    sne also: "pool", "settings", "chosen" (id, cluster, distance to its centre,
                    x, y), "embeddings" (path, fingerprint, checkpoint sha256), "code_version"
    MANIFEST.png    sne: the t-SNE map of the pool coloured by network family (by k-means cluster
                    where there are no families, as on WOMD) and by SDC manoeuvre, the chosen marked
    MANIFEST.md     sne: how the chosen K spread over families and manoeuvres against the pool
    MANIFEST.map.parquet  sne: the pool's map (id, x, y, cluster, chosen, family, intention)
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.store.sample_config import DEFAULT_POOL, SampleConfig, SneSettings
from pipeline.store.subset import subset_ids
from pipeline.util import lock
from pipeline.util.atomic import atomic_path, write_json_atomic
from pipeline.util.input_error import InputError
from pipeline.util.provenance import code_version
from pipeline.util.stage_choices import Method

MIN_POOL = 8  # fewer points do not make a t-SNE map (openTSNE needs 3·perplexity < M)


def random_subset(ids: list[str], k: int, seed: int) -> list[str]:
    """K of the ids, uniformly without replacement, in store order."""
    if not 1 <= k <= len(ids):
        raise InputError(f"--k must be in 1..{len(ids)} (the split has {len(ids)} scenarios), got {k}")
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(len(ids), size=k, replace=False))
    return [ids[i] for i in chosen]


def principal_components(x: np.ndarray, dims: int) -> np.ndarray:
    """(M, dims) projection of (M, D) points on their first `dims` principal components (the
    centred points times the covariance's leading eigenvectors, each signed so that its largest
    entry is positive: the same in any process)."""
    centred = x - x.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)  # ascending eigenvalues
    top = vectors[:, ::-1][:, :dims]
    top *= np.sign(top[np.argmax(np.abs(top), axis=0), np.arange(top.shape[1])])
    return centred @ top


def uses_pca(points: int, dims: int, s: SneSettings) -> bool:
    """Whether a pool of `points` latents of `dims` is mapped from its principal components."""
    return points > s.pca_above and dims > s.pca_dims


def tsne_map(vectors: np.ndarray, seed: int, s: SneSettings) -> np.ndarray:
    """(M, 2) float64 t-SNE map of (M, D) latents; the same for any thread count.

    openTSNE's approximate neighbour search (Annoy) gives different neighbours with more threads,
    so it runs on one thread; the FFT gradient iterations, where the time goes, use `n_jobs` (their
    result does not depend on it: tested). Pools under `bh_below` points use Barnes-Hut on one
    thread instead (FFT's fixed cost dominates there)."""
    from openTSNE import TSNE, affinity, initialization

    x = vectors.astype(np.float64)
    if uses_pca(*x.shape, s):
        x = principal_components(x, s.pca_dims)
    perplexity = min(s.perplexity, max((len(x) - 1) / 3.0, 1.0))  # openTSNE needs 3·perplexity < M
    aff = affinity.PerplexityBasedNN(x, perplexity=perplexity, n_jobs=1, random_state=seed)
    if s.initialization == "pca":
        init = initialization.pca(x, random_state=seed)
    else:
        init = initialization.random(len(x), random_state=seed)
    jobs = s.n_jobs if s.n_jobs > 0 else (os.cpu_count() or 1)
    method = "fft"
    if len(x) < s.bh_below:
        method, jobs = "bh", 1
    tsne = TSNE(n_components=2, early_exaggeration_iter=s.early_exaggeration_iter, n_iter=s.n_iter,
                negative_gradient_method=method, n_jobs=jobs, random_state=seed, verbose=False)  # fmt: skip
    return np.asarray(tsne.fit(affinities=aff, initialization=init), dtype=np.float64)


def kmeans_centres(points: np.ndarray, k: int, seed: int, n_init: int) -> tuple[np.ndarray, np.ndarray]:
    """(centres (K, 2), cluster of every point (M,)) by k-means on the map."""
    from sklearn.cluster import KMeans

    km = KMeans(n_clusters=k, n_init=n_init, random_state=seed).fit(points)
    return km.cluster_centers_, km.labels_


def nearest_unique(points: np.ndarray, centres: np.ndarray, candidates: int) -> tuple[np.ndarray, np.ndarray]:
    """(index of the point chosen for each centre (K,), its distance (K,)), all different.

    Greedy in increasing distance over each centre's `candidates` nearest points; a centre left
    without a free candidate takes the nearest free point of all."""
    from sklearn.neighbors import NearestNeighbors

    k = len(centres)
    if k > len(points):
        raise InputError(f"--k {k} exceeds the pool's {len(points)} scenarios")
    c = min(candidates, len(points))
    dist, idx = NearestNeighbors(n_neighbors=c).fit(points).kneighbors(centres)  # (K, c)
    order = np.lexsort((idx.reshape(-1), np.repeat(np.arange(k), c), dist.reshape(-1)))  # distance, centre, point
    chosen, taken = np.full(k, -1), np.zeros(len(points), bool)
    for flat in order:
        i, j = divmod(int(flat), c)
        p = idx[i, j]
        if chosen[i] < 0 and not taken[p]:
            chosen[i], taken[p] = p, True
    for i in np.flatnonzero(chosen < 0):  # rare: every candidate went to nearer centres
        d = np.linalg.norm(points - centres[i], axis=1)
        d[taken] = np.inf
        chosen[i] = int(np.argmin(d))
        taken[chosen[i]] = True
    return chosen, np.linalg.norm(points[chosen] - centres, axis=1)


@dataclass(frozen=True)
class SneResult:
    pool: np.ndarray  # (M,) indices into the embeddings, ascending
    coords: np.ndarray  # (M, 2) the map
    cluster: np.ndarray  # (M,) k-means cluster of every pool point
    chosen: np.ndarray  # (K,) indices into the pool, one per cluster (cluster i -> chosen[i])
    distance: np.ndarray  # (K,) to the cluster's centre on the map


def sne_sample(vectors: np.ndarray, k: int, pool: int, seed: int, s: SneSettings) -> SneResult:
    """SNE-Sampling of K of the (N, D) latents (module docstring); a pure function of its arguments."""
    n = len(vectors)
    if not MIN_POOL <= pool <= n:
        raise InputError(f"--pool must be in {MIN_POOL}..{n} (the embeddings hold {n} scenarios), got {pool}")
    if not 1 <= k <= pool:
        raise InputError(f"--k must be in 1..{pool} (the pool's size), got {k}")
    rng = np.random.default_rng(seed)
    members = np.sort(rng.choice(n, size=pool, replace=False))
    coords = tsne_map(vectors[members], seed, s)
    centres, cluster = kmeans_centres(coords, k, seed, s.kmeans_n_init)
    chosen, distance = nearest_unique(coords, centres, s.candidates)
    return SneResult(members, coords, cluster, chosen, distance)


def run(cfg: SampleConfig) -> dict:
    """Write the subset manifest (and for sne its picture, table and map); returns the manifest.
    The writer lock .F.lock beside F keeps a second `ecd sample --out F` out while this one writes."""
    guard = Path(cfg.out).with_name(f".{Path(cfg.out).name}.lock")
    lock.acquire(guard, f"{cfg.out} (a subset manifest)", "wait for it to finish, or choose another --out")
    try:
        return _run(cfg)
    finally:
        lock.release(guard)


def _run(cfg: SampleConfig) -> dict:
    from pipeline.store.loader import ScenarioStore, store_hash  # here: the SNE functions need no torch

    store = Path(cfg.store)
    ids = ScenarioStore(store).ids(cfg.split)
    base = {"method": str(cfg.method), "k": cfg.k, "seed": cfg.seed, "store": str(store), "split": cfg.split,
            "store_manifest_sha256": store_hash(store)}  # fmt: skip
    excluded: set[str] = set()
    if cfg.exclude is not None:  # drawn from the split without the excluded ids (checked to be the split's)
        excluded = set(subset_ids(ids, cfg.exclude, cfg.split, store))
        ids = [i for i in ids if i not in excluded]
        base |= {"exclude": str(cfg.exclude), "excluded": len(excluded)}
    if cfg.method is Method.RANDOM:
        manifest = base | {"ids": random_subset(ids, cfg.k, cfg.seed)}
        write_json_atomic(Path(cfg.out), manifest)
        return manifest
    return _sne(cfg, base, ids, excluded)


def _sne(cfg: SampleConfig, base: dict, split_ids: list[str], excluded: set[str]) -> dict:
    from pipeline.store.embeddings import read_embeddings

    if cfg.embeddings is None:
        raise InputError("--method sne needs --embeddings EMB (from `ecd embed`)")
    emb = read_embeddings(cfg.embeddings)
    if emb.manifest.get("store_manifest_sha256") != base["store_manifest_sha256"]:
        raise InputError(f"{cfg.embeddings}: embeddings of another store ({emb.manifest.get('store')}), "
                         f"not of {cfg.store}; re-run `ecd embed --store {cfg.store}`")  # fmt: skip
    if emb.manifest.get("split") != cfg.split:
        raise InputError(f"{cfg.embeddings}: embeddings of split {emb.manifest.get('split')!r}, not {cfg.split!r}")
    missing = sorted(set(emb.ids) - set(split_ids) - excluded)
    if missing:
        raise InputError(f"{cfg.embeddings}: scenario {missing[0]!r} is not in split {cfg.split!r} of {cfg.store}")
    if excluded:  # the excluded ids' latents left out
        keep = np.array([i not in excluded for i in emb.ids], dtype=bool)
        emb = replace(emb, ids=[i for i, k in zip(emb.ids, keep, strict=True) if k], vectors=emb.vectors[keep],
                      family=[f for f, k in zip(emb.family, keep, strict=True) if k],
                      intention=[t for t, k in zip(emb.intention, keep, strict=True) if k])  # fmt: skip
    pool = cfg.pool if cfg.pool is not None else min(len(emb.ids), DEFAULT_POOL)
    res = sne_sample(emb.vectors, cfg.k, pool, cfg.seed, cfg.sne)
    pool_ids = [emb.ids[i] for i in res.pool]
    chosen_ids = [pool_ids[i] for i in res.chosen]
    position = {sid: n for n, sid in enumerate(split_ids)}
    order = np.argsort([position[i] for i in chosen_ids], kind="stable")  # the manifest lists ids in store order
    chosen = [{"id": chosen_ids[i], "cluster": int(i), "distance": round(float(res.distance[i]), 6),
               "x": round(float(res.coords[res.chosen[i], 0]), 6), "y": round(float(res.coords[res.chosen[i], 1]), 6)}
              for i in order]  # fmt: skip
    manifest = base | {
        "pool": pool, "settings": asdict(cfg.sne),
        "embeddings": {"path": str(cfg.embeddings), "fingerprint": emb.manifest.get("fingerprint"),
                       "checkpoint_sha256": emb.manifest.get("checkpoint_sha256"), "dims": int(emb.vectors.shape[1])},
        "ids": [c["id"] for c in chosen], "chosen": chosen, "code_version": code_version(),
    }  # fmt: skip
    out = Path(cfg.out)
    family = [emb.family[i] for i in res.pool]
    intention = [emb.intention[i] for i in res.pool]
    is_chosen = np.zeros(pool, bool)
    is_chosen[res.chosen] = True
    table = pa.table({
        "scenario_id": pool_ids, "x": res.coords[:, 0], "y": res.coords[:, 1], "cluster": res.cluster.astype(np.int32),
        "chosen": is_chosen, "family": family, "intention": intention,
    })  # fmt: skip
    with atomic_path(out.with_suffix(".map.parquet")) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    with atomic_path(out.with_suffix(".md")) as tmp:
        tmp.write_text(spread_table(family, intention, is_chosen))
    plot_map(res.coords, family, intention, res.cluster, is_chosen, out.with_suffix(".png"),
             f"SNE-Sampling: K = {cfg.k} of a pool of {pool} (seed {cfg.seed})")  # fmt: skip
    write_json_atomic(out, manifest)  # last: a manifest on disk means everything beside it is complete
    return manifest


def spread_table(family: list, intention: list, chosen: np.ndarray) -> str:
    """Markdown: counts and shares of each family and manoeuvre in the pool and among the chosen."""
    lines = []
    for title, labels in (("network family", family), ("SDC manoeuvre", intention)):
        if all(v is None for v in labels):
            continue
        pool_count = Counter(labels)
        chosen_count = Counter(v for v, c in zip(labels, chosen, strict=True) if c)
        n, k = len(labels), int(chosen.sum())
        lines += [f"| {title} | pool | pool % | chosen | chosen % |", "|---|---|---|---|---|"]
        for v in sorted(pool_count, key=lambda x: (-pool_count[x], str(x))):
            lines.append(f"| {v} | {pool_count[v]} | {100 * pool_count[v] / n:.1f} | {chosen_count[v]} | "
                         f"{100 * chosen_count[v] / k:.1f} |")  # fmt: skip
        lines.append("")
    return "\n".join(lines)


RARE_SHARE = 0.10  # plot_map: a class of at most this share of the pool is drawn on top, larger, marked rare


def plot_map(coords, family, intention, cluster, chosen, path: Path, title: str) -> None:
    """The t-SNE map: coloured by family (by cluster without families) and by manoeuvre; the chosen
    marked. Classes are drawn from the most to the least common, so the rare ones (at most
    RARE_SHARE of the pool) lie on top, larger, with their counts in the legend."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 5.6), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    has_family = any(v is not None for v in family)
    panels = [("network family", family) if has_family else ("k-means cluster", None), ("SDC manoeuvre", intention)]
    for ax, (name, labels) in zip(axes, panels, strict=True):
        if labels is None:
            ax.scatter(coords[:, 0], coords[:, 1], c=cluster % 20, cmap="tab20", s=3, linewidths=0)
        else:
            counts = Counter(str(x) for x in labels)
            colour = {v: f"C{i % 10}" for i, v in enumerate(sorted(counts))}  # by name: the same in every picture
            for v, n in sorted(counts.items(), key=lambda vn: (-vn[1], vn[0])):
                keep = np.array([str(x) == v for x in labels])
                rare = n <= RARE_SHARE * len(labels)
                ax.scatter(coords[keep, 0], coords[keep, 1], s=9 if rare else 3, linewidths=0, color=colour[v],
                           label=f"{v} ({n}{', rare' if rare else ''})")  # fmt: skip
            ax.legend(markerscale=4, fontsize=8, loc="best")
        ax.scatter(coords[chosen, 0], coords[chosen, 1], s=14, marker="x", color="black", linewidths=0.8,
                   label="chosen")  # fmt: skip
        ax.set_title(f"{title}: coloured by {name}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def report(cfg: SampleConfig, manifest: dict) -> str:
    extra = (
        f", pool {manifest['pool']}; wrote {Path(cfg.out).with_suffix('.png')} and .md" if "pool" in manifest else ""
    )
    return f"wrote {cfg.out}: {len(manifest['ids'])} of split {cfg.split!r} ({cfg.method}, seed {cfg.seed}){extra}"
