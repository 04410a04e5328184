"""Confidence intervals for episode rates and paired differences (95 % by default).

- A rate (AR, OR, CR: share of episodes with a flag): Wilson score interval, which stays inside
  [0, 1] and behaves at 0 % and 100 % (where the normal approximation gives a zero-width interval).
- A mean (PR: mean final progress): mean ± z·s/√n (normal approximation), clipped to [0, 1].
- A mean of a [0, 1] score that is itself a mean of rates (AR[95:75]: each episode scores the
  share of the five thresholds it reached): the Wilson interval at p = the mean. Such a score's
  variance is at most p(1 − p), so the interval is conservative, and unlike the normal
  approximation it does not collapse to a point at 0 % or 100 %.
- A mean over classes (the published "average over classes": the plain mean of the per-class
  means of the classes present): its standard error is √(Σ_k s_k²/n_k) / K over the K classes
  (independent groups), interval ± z·SE, clipped to [0, 1].
- A paired difference of two planners on the same episodes (same scenarios, same shifts): mean of
  the per-episode differences ± z·s_d/√n; "significant" when the interval excludes 0. For binary
  flags this is the normal approximation of McNemar's test; with no discordant pair the
  difference is exactly 0 and not significant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Z95 = 1.959963984540054


@dataclass(frozen=True)
class Estimate:
    value: float
    low: float
    high: float
    n: int

    def scaled(self, k: float) -> Estimate:
        return Estimate(self.value * k, self.low * k, self.high * k, self.n)


def wilson(successes: float, n: int, z: float = Z95) -> Estimate:
    """successes: a count, or the sum of [0, 1] scores (a conservative interval for their mean)."""
    if n == 0:
        return Estimate(math.nan, math.nan, math.nan, 0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return Estimate(p, max(0.0, centre - half), min(1.0, centre + half), n)


def mean_interval(values: np.ndarray, z: float = Z95, lo: float = 0.0, hi: float = 1.0) -> Estimate:
    v = np.asarray(values, dtype=np.float64)
    n = v.size
    if n == 0:
        return Estimate(math.nan, math.nan, math.nan, 0)
    m = float(v.mean())
    half = z * float(v.std(ddof=1)) / math.sqrt(n) if n > 1 else 0.0
    return Estimate(m, max(lo, m - half), min(hi, m + half), n)


def class_mean_interval(values: np.ndarray, classes: np.ndarray, z: float = Z95) -> Estimate:
    """Mean of the per-class means over the classes present in `classes` (one label per value)."""
    v = np.asarray(values, dtype=np.float64)
    c = np.asarray(classes)
    present = list(dict.fromkeys(c.tolist()))
    if not present:
        return Estimate(math.nan, math.nan, math.nan, 0)
    means, variances = [], []
    for k in present:
        g = v[c == k]
        means.append(float(g.mean()))
        variances.append(float(g.var(ddof=1)) / g.size if g.size > 1 else 0.0)
    m = float(np.mean(means))
    half = z * math.sqrt(sum(variances)) / len(present)
    return Estimate(m, max(0.0, m - half), min(1.0, m + half), int(v.size))


@dataclass(frozen=True)
class PairedDifference:
    diff: float  # mean of (a - b)
    low: float
    high: float
    n: int

    @property
    def significant(self) -> bool:
        return self.n > 1 and (self.low > 0 or self.high < 0)


def paired_difference(a: np.ndarray, b: np.ndarray, z: float = Z95) -> PairedDifference:
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    n = d.size
    if n == 0:
        return PairedDifference(math.nan, math.nan, math.nan, 0)
    m = float(d.mean())
    half = z * float(d.std(ddof=1)) / math.sqrt(n) if n > 1 else 0.0
    return PairedDifference(m, m - half, m + half, n)
