"""Ramer–Douglas–Peucker simplification of many polylines at once, without recursion.

Recursive RDP splits every interval at its farthest interior point while that distance exceeds
epsilon; the splits of different intervals are independent. So all intervals of all polylines
are refined together, one vectorised round per recursion depth:

    keep = first and last point of every polyline
    repeat: for each interval between consecutive kept points, d* = max distance of its interior
            points to the segment; keep the first point reaching d* where d* > epsilon
    until no interval splits

Distance is to the segment (not the infinite line), as in GEOS/shapely `simplify`, so closed
loops (first point == last point) simplify sensibly. The result equals recursive RDP.
"""

from __future__ import annotations

import numpy as np


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance of points p (N, 2) to segments a-b (N, 2) each. Metres in, metres out."""
    abx, aby = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    apx, apy = p[:, 0] - a[:, 0], p[:, 1] - a[:, 1]
    denom = abx * abx + aby * aby
    t = np.divide(apx * abx + apy * aby, denom, out=np.zeros_like(denom), where=denom > 0)
    np.clip(t, 0.0, 1.0, out=t)
    return np.hypot(apx - t * abx, apy - t * aby)


def rdp_keep(points: np.ndarray, starts: np.ndarray, epsilon: float) -> np.ndarray:
    """Which points RDP keeps.

    points: (N, 2) float, polylines stored back to back.
    starts: (N,) bool, True at the first point of each polyline (starts[0] must be True).
    epsilon: tolerance in metres (a point is kept if it is farther than epsilon).
    Returns keep: (N,) bool.

    Only points of intervals that may still split stay active: an interval whose farthest
    point is within epsilon is final, so total work is about N log N rather than N per round.
    """
    n = points.shape[0]
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep
    if not starts[0]:
        raise ValueError("starts[0] must be True")
    pts = points.astype(np.float64, copy=False)
    ends = np.roll(starts, -1)
    ends[-1] = True
    keep |= starts | ends
    active = np.flatnonzero(~keep)  # (M,) interior points whose interval is not final yet
    while active.size:
        kept = np.flatnonzero(keep)  # (K,) sorted
        iv = np.searchsorted(kept, active, side="right") - 1  # interval of each active point
        a, b = kept[iv], kept[iv + 1]
        d = point_segment_distance(pts[active], pts[a], pts[b])
        # active is sorted, so iv is non-decreasing: each interval's points are one contiguous run.
        change = np.ones(iv.shape[0], dtype=bool)
        change[1:] = iv[1:] != iv[:-1]
        run_max = np.maximum.reduceat(d, np.flatnonzero(change))  # (R,) farthest distance per interval
        best = run_max[np.cumsum(change) - 1]  # (M,) that of each point's interval
        splits = best > epsilon  # (M,) the point's interval splits this round
        chosen = np.flatnonzero(splits & (d == best))
        # First point reaching the maximum in each interval (ties -> lowest index, as GEOS).
        chosen_iv = iv[chosen]
        first = np.ones(chosen.shape[0], dtype=bool)
        first[1:] = chosen_iv[1:] != chosen_iv[:-1]
        new = active[chosen[first]]
        keep[new] = True
        active = active[splits & ~keep[active]]
    return keep


def rdp_reference(points: np.ndarray, epsilon: float) -> np.ndarray:
    """Plain recursive RDP of one polyline (test reference). Returns keep (N,) bool."""
    n = len(points)
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep
    keep[0] = keep[-1] = True

    def recurse(i: int, j: int) -> None:
        if j - i < 2:
            return
        d = point_segment_distance(points[i + 1 : j], np.repeat(points[i : i + 1], j - i - 1, 0),
                                   np.repeat(points[j : j + 1], j - i - 1, 0))  # fmt: skip
        k = int(np.argmax(d))
        if d[k] > epsilon:
            keep[i + 1 + k] = True
            recurse(i, i + 1 + k)
            recurse(i + 1 + k, j)

    recurse(0, n - 1)
    return keep
