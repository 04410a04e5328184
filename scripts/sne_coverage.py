"""How well each subset covers its pool: SNE-sampled against random subsets of the same pool.

    .venv/bin/python scripts/sne_coverage.py runs/sne/emb-train runs/sne > runs/sne/coverage.md

For every pair of manifests RUNS/{sne,random}-{K}-s{seed}.json (scripts/sne_synthetic.sh) one row per
method with:
- latent gap: the mean, over the pool, of the Euclidean distance from a scenario's encoder latent to
  the nearest chosen scenario's latent (smaller = the subset leaves fewer scenarios far from any
  chosen one); its 95th percentile beside it;
- map gap: the same on the 2-D t-SNE map of the SNE manifest of that K and seed (RUNS/sne-K-sS.map.parquet),
  the space SNE optimises;
- family TV / manoeuvre TV: the total-variation distance between the subset's and the pool's
  family and manoeuvre shares (0 = the same make-up), in percentage points;
- rarest: how many of the pool's rarest manoeuvre the subset holds, against the count proportional
  to its share.

Then the rare classes (issue 29): every intention class and network family with at most --rare of
the pool (default 10 %), how many scenarios of it each subset holds, with the count expected under
random sampling (K · n_c / N, the hypergeometric mean) and the central 95 % range of that count
under random sampling (hypergeometric quantiles, `hypergeom_range`) in the header: an SNE count outside the range is
coverage that random sampling would rarely give.

Last, whether each rare class is a mode of its own: the share of its scenarios' 10 nearest
neighbours that are of the same class, in latent space and on the first whole-pool map, beside the
class's pool share (`mode_table`).

With --queries EMB (the `ecd embed` output of other scenarios from the same checkpoint, e.g. the
validation split), the mean latent distance from those scenarios to each subset's nearest chosen
one, overall and per class (`query_gap_table`): how close each subset comes to what it is tested on.

Reads the `ecd embed` output directly (docs/sampling.md): manifest.json lists the Parquet shards,
whose columns are scenario_id, vector (fixed-size float32 list), family and intention.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

_MANIFEST = re.compile(r"^(?P<method>sne|random)-(?P<k>\d+)-s(?P<seed>\d+)\.json$")


@dataclass(frozen=True)
class Embeddings:
    ids: list[str]
    vectors: np.ndarray  # (N, dims) float32
    family: list[str | None]
    intention: list[str]


def read_embeddings(path: Path) -> Embeddings:
    """Every scenario's latent, family and intention class from an `ecd embed` directory's shards."""
    manifest = path / "manifest.json"
    if not manifest.is_file():
        raise SystemExit(f"{path}: no embeddings (manifest.json missing; run `ecd embed`)")
    table = pa.concat_tables([pq.read_table(path / name) for name in json.loads(manifest.read_text())["shards"]])
    vectors = table.column("vector").combine_chunks().values.to_numpy().reshape(table.num_rows, -1)
    ids = table.column("scenario_id").to_pylist()
    if not np.isfinite(vectors).all():
        raise SystemExit(f"{path}: non-finite latents")
    return Embeddings(ids, vectors.astype(np.float32), table.column("family").to_pylist(),
                      table.column("intention").to_pylist())  # fmt: skip


def nearest_gap(points: np.ndarray, chosen: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """(N,) distance from each point (N, D) to its nearest chosen point (K, D)."""
    out = np.empty(len(points))
    c2 = (chosen.astype(np.float64) ** 2).sum(1)
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk].astype(np.float64)
        d2 = (p**2).sum(1)[:, None] + c2[None, :] - 2.0 * p @ chosen.T.astype(np.float64)
        out[s : s + chunk] = np.sqrt(np.maximum(d2.min(1), 0.0))
    return out


def total_variation(labels: list, chosen: np.ndarray) -> float:
    """Half the L1 distance between the chosen rows' label shares and all rows' shares, in %."""
    pool, sub = Counter(labels), Counter(v for v, c in zip(labels, chosen, strict=True) if c)
    n, k = len(labels), int(chosen.sum())
    return 50.0 * sum(abs(pool[v] / n - sub[v] / k) for v in pool)


def hypergeom_range(pool: int, n: int, k: int, mass: float = 0.95) -> tuple[int, int]:
    """The central `mass` range of the count of a class of n in a uniform sample of k of `pool`
    (hypergeometric; the lowest and the highest count whose tail probabilities reach (1 - mass) / 2)."""
    counts = np.arange(max(0, k - (pool - n)), min(n, k) + 1)
    log_c = lambda a, b: math.lgamma(a + 1) - math.lgamma(b + 1) - math.lgamma(a - b + 1)  # noqa: E731
    pmf = np.exp([log_c(n, c) + log_c(pool - n, k - c) - log_c(pool, k) for c in counts])
    cdf, tail = np.cumsum(pmf), (1 - mass) / 2
    return int(counts[np.searchsorted(cdf, tail)]), int(counts[np.searchsorted(cdf, 1 - tail)])


def rare_classes(emb: Embeddings, share: float) -> list[tuple[str, str, int]]:
    """(grouping, class, pool count) of every intention class and family with at most `share` of the pool."""
    out = []
    for by, labels in (("intention", emb.intention), ("family", emb.family)):
        for label, n in sorted(Counter(v for v in labels if v is not None).items()):
            if n <= share * len(labels):
                out.append((by, label, n))
    return out


def rare_table(emb: Embeddings, row: dict[str, int], found: list, share: float) -> str:
    """Per subset manifest, its count of each rare class; the header gives the count under random sampling."""
    rare = rare_classes(emb, share)
    if not rare:
        return f"No intention class or family has {100 * share:g} % of the pool or less."
    ks = sorted({k for k, *_ in found})
    head = ["K", "seed", "method"]
    for by, label, n in rare:
        ranges = "; ".join(f"K={k}: {k * n / len(emb.ids):.1f} {list(hypergeom_range(len(emb.ids), n, k))}" for k in ks)
        head.append(f"{label} ({by}, {n} of {len(emb.ids)}; random: {ranges})")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    labels = {"intention": emb.intention, "family": emb.family}
    for k, seed, _, path in found:
        chosen = [row[i] for i in json.loads(path.read_text())["ids"]]
        counts = [sum(labels[by][i] == label for i in chosen) for by, label, _ in rare]
        lines.append(f"| {k} | {seed} | {path.name.split('-')[0]} | " + " | ".join(map(str, counts)) + " |")
    return "\n".join(lines)


def neighbour_labels(points: np.ndarray, k: int) -> np.ndarray:
    """(N, k) row indices of each point's k nearest other points (Euclidean), as `ecd sample` finds
    its picks (scikit-learn's NearestNeighbors; queried on its own points, a point is not its own)."""
    from sklearn.neighbors import NearestNeighbors

    return NearestNeighbors(n_neighbors=k).fit(points).kneighbors(return_distance=False)


def mode_table(emb: Embeddings, xy: np.ndarray | None, share: float, k: int = 10) -> str:
    """Whether each rare class is a mode of its own: the share of its scenarios' k nearest neighbours
    that are of the same class, in latent space and on the map, against the class's pool share (what
    neighbours drawn at random would give). A class with a high same-class share but a small map area
    (a tight cluster) gets few k-means picks; one spread thinly over its own regions gets many."""
    rare = rare_classes(emb, share)
    spaces = [("latent", neighbour_labels(emb.vectors, k))]
    if xy is not None:
        spaces.append(("map", neighbour_labels(xy, k)))
    head = ["class", "grouping", "pool share [%]"] + [f"same-class {k}-NN, {name} [%]" for name, _ in spaces]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    labels = {"intention": np.array(emb.intention, object), "family": np.array(emb.family, object)}
    for by, label, n in rare:
        members = labels[by] == label
        cells = [label, by, f"{100 * n / len(emb.ids):.1f}"]
        cells += [f"{100 * (labels[by][nn[members]] == label).mean():.1f}" for _, nn in spaces]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def query_gap_table(emb: Embeddings, queries: Embeddings, row: dict[str, int], found: list) -> str:
    """Per subset manifest, the mean latent distance from the query scenarios (e.g. the validation split's
    latents from the same checkpoint) to the nearest chosen scenario: over all queries, and per
    intention class and family of the queries."""
    labels = {"intention": np.array(queries.intention, object), "family": np.array(queries.family, object)}
    groups = [(by, c) for by in ("intention", "family") for c in sorted({v for v in labels[by] if v is not None})]
    head = ["K", "seed", "method", "all"] + [f"{c} ({by})" for by, c in groups]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for k, seed, _, path in found:
        chosen = [row[i] for i in json.loads(path.read_text())["ids"]]
        gap = nearest_gap(queries.vectors, emb.vectors[chosen])
        cells = [f"{gap.mean():.3f}"] + [f"{gap[labels[by] == c].mean():.3f}" for by, c in groups]
        lines.append(f"| {k} | {seed} | {path.name.split('-')[0]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def read_map(path: Path, row: dict[str, int], n: int) -> np.ndarray | None:
    """(N, 2) map coordinates in the embeddings' row order, or None when the map is of another pool."""
    t = pq.read_table(path)
    if t.num_rows != n:  # the map is of a pool smaller than the embeddings: not comparable
        return None
    xy = np.zeros((n, 2))
    xy[[row[i] for i in t.column("scenario_id").to_pylist()]] = np.stack(
        [t.column("x").to_numpy(), t.column("y").to_numpy()], 1
    )
    return xy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("embeddings", type=Path)
    ap.add_argument("runs", type=Path)
    ap.add_argument("--queries", type=Path, help="`ecd embed` output of other scenarios (e.g. the validation split)")
    ap.add_argument("--rare", type=float, default=0.10, help="a class with at most this share of the pool is rare")
    args = ap.parse_args()
    emb = read_embeddings(args.embeddings)
    row = {sid: i for i, sid in enumerate(emb.ids)}
    rarest = min(Counter(emb.intention).items(), key=lambda kv: (kv[1], kv[0]))
    lines = [
        "| K | seed | method | latent gap (mean / p95) | map gap (mean / p95) | family TV [pp] | "
        f"manoeuvre TV [pp] | {rarest[0]} (proportional) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    found = sorted(
        (int(m["k"]), int(m["seed"]), m["method"] == "random", p)
        for p in args.runs.glob("*.json")
        if (m := _MANIFEST.match(p.name))
    )
    for k, seed, _, path in found:
        method = path.name.split("-")[0]
        map_file = args.runs / f"sne-{k}-s{seed}.map.parquet"
        ids = json.loads(path.read_text())["ids"]
        chosen = np.zeros(len(emb.ids), bool)
        chosen[[row[i] for i in ids]] = True
        gap = nearest_gap(emb.vectors, emb.vectors[chosen])
        cells = [f"{gap.mean():.3f} / {np.percentile(gap, 95):.3f}"]
        xy = read_map(map_file, row, len(emb.ids)) if map_file.is_file() else None
        if xy is None:
            cells.append("—")
        else:
            mgap = nearest_gap(xy, xy[chosen])
            cells.append(f"{mgap.mean():.2f} / {np.percentile(mgap, 95):.2f}")
        fam = total_variation(emb.family, chosen) if any(f is not None for f in emb.family) else float("nan")
        man = total_variation(emb.intention, chosen)
        n_rare = sum(emb.intention[i] == rarest[0] for i in np.flatnonzero(chosen))
        expected = k * rarest[1] / len(emb.ids)
        lines.append(
            f"| {k} | {seed} | {method} | {cells[0]} | {cells[1]} | {fam:.1f} | {man:.1f} | {n_rare} ({expected:.1f}) |"
        )
    print("\n".join(lines))
    print()
    print(rare_table(emb, row, found, args.rare))
    maps = sorted(args.runs.glob("sne-*-s*.map.parquet"))
    xy = read_map(maps[0], row, len(emb.ids)) if maps else None
    if rare_classes(emb, args.rare):
        print()
        print(f"Map: {maps[0].name if xy is not None else 'none of the whole pool'}")
        print()
        print(mode_table(emb, xy, args.rare))
    if args.queries is not None:
        print()
        print(f"Mean latent distance from the scenarios of {args.queries} to the nearest chosen one:")
        print()
        print(query_gap_table(emb, read_embeddings(args.queries), row, found))


if __name__ == "__main__":
    main()
