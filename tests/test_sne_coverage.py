"""scripts/sne_coverage.py's count range under random sampling, against enumerating every subset."""

from __future__ import annotations

import itertools
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

from sne_coverage import hypergeom_range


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
