"""scripts/sne_coverage.py: the count range under random sampling against enumerating every subset; the
neighbour search against a loop; the same-class neighbour shares and the query gaps on hand-made pools."""

from __future__ import annotations

import itertools
import math
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

import numpy as np
from sne_coverage import Embeddings, hypergeom_range, mode_table, neighbour_labels, query_gap_table


def test_the_random_range_is_the_central_95_percent_of_the_exact_count_distribution():
    for pool, n, k in ((12, 3, 5), (10, 4, 4), (9, 1, 3), (11, 6, 7)):
        counts = Counter(sum(i < n for i in subset) for subset in itertools.combinations(range(pool), k))
        total = sum(counts.values())
        cdf, acc = {}, 0
        for c in sorted(counts):
            acc += counts[c]
            cdf[c] = acc / total
        low = min(c for c in cdf if cdf[c] >= 0.025)
        high = min(c for c in cdf if cdf[c] >= 0.975)
        assert hypergeom_range(pool, n, k) == (low, high), (pool, n, k)


def test_neighbours_are_the_k_nearest_other_points_found_by_a_loop():
    points = np.random.default_rng(0).normal(size=(37, 3))
    found = neighbour_labels(points, 4)
    for i, p in enumerate(points):
        dist = sorted((math.dist(p, q), j) for j, q in enumerate(points) if j != i)
        assert set(found[i]) == {j for _, j in dist[:4]}, i


def test_a_separate_cluster_is_its_own_mode_and_a_scattered_class_is_not():
    rng = np.random.default_rng(1)
    # 90 common points in a blob, 6 "island" points far away together, 4 "scattered" inside the blob
    vectors = np.concatenate([rng.normal(size=(94, 2)), rng.normal(size=(6, 2)) * 0.1 + 50.0]).astype(np.float32)
    intention = ["straight"] * 90 + ["u_turn_left"] * 4 + ["stationary"] * 6
    emb = Embeddings([f"s{i}" for i in range(100)], vectors, ["grid"] * 100, intention)
    rows = {
        line.split(" | ")[0].strip("| "): line.split(" | ") for line in mode_table(emb, None, 0.1, k=5).splitlines()
    }
    assert rows["stationary"][2] == "6.0" and rows["stationary"][3].strip(" |") == "100.0"  # 5 of its 5 others
    assert float(rows["u_turn_left"][3].strip(" |")) < 50.0  # its neighbours are mostly the blob's
    assert "straight" not in rows  # 90 % of the pool: not rare


def test_query_gaps_are_the_distances_to_the_nearest_chosen_scenario_per_class(tmp_path):
    pool = Embeddings(["a", "b", "c"], np.array([[0, 0], [10, 0], [0, 5]], np.float32), ["grid"] * 3, ["straight"] * 3)
    queries = Embeddings(
        ["q1", "q2", "q3"],
        np.array([[3, 4], [10, 1], [0, 8]], np.float32),  # nearest of {a, b}: a at 5, b at 1, a at 8
        ["grid", "highway", "grid"],
        ["straight", "u_turn_left", "straight"],
    )
    manifest = tmp_path / "sne-2-s0.json"
    manifest.write_text('{"ids": ["a", "b"]}')
    table = query_gap_table(pool, queries, {"a": 0, "b": 1, "c": 2}, [(2, 0, False, manifest)])
    head, _, row = table.splitlines()
    assert head.split(" | ")[3:] == ["all", "straight (intention)", "u_turn_left (intention)", "grid (family)",
                                     "highway (family) |"]  # fmt: skip
    assert row == "| 2 | 0 | sne | 4.667 | 6.500 | 1.000 | 6.500 | 1.000 |"
