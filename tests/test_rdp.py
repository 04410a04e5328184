"""Batched RDP against recursive RDP and GEOS (shapely); rectangle segments against hand geometry."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from shapely.geometry import LineString

from pipeline.store.rdp import point_segment_distance, rdp_keep, rdp_reference
from pipeline.store.segments import polyline_segments, run_starts


def _random_polyline(rng: np.random.Generator, n: int, kind: str) -> np.ndarray:
    steps = rng.normal(0.0, 1.0, (n, 2)) * rng.uniform(0.2, 5.0)
    pts = np.cumsum(steps, axis=0) + rng.uniform(-100, 100, 2)
    if kind == "repeats" and n > 1:
        idx = np.sort(rng.integers(0, n, n))  # runs of repeated points
        pts = pts[idx]
    elif kind == "loop" and n > 2:
        pts[-1] = pts[0]
    elif kind == "grid":
        pts = np.round(pts)  # exact ties and collinear runs are common on a grid
    return pts


def _batch(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    kinds = ["walk", "repeats", "loop", "grid"]
    return [_random_polyline(rng, int(rng.integers(1, 61)), kinds[i % 4]) for i in range(count)]


def _stack(polys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    points = np.concatenate(polys)
    starts = np.zeros(points.shape[0], dtype=bool)
    starts[np.cumsum([0] + [len(p) for p in polys[:-1]])] = True
    return points, starts


def _py_point_segment(p, a, b) -> float:
    ax, ay = a
    bx, by = b
    px, py = p
    dx, dy = bx - ax, by - ay
    den = dx * dx + dy * dy
    t = 0.0 if den == 0 else max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / den))
    return math.hypot(px - (ax + t * dx), py - (ay + t * dy))


# ----------------------------------------------------------------------------------- distance


def test_point_segment_distance_hand_values():
    p = np.array([[5.0, 3.0], [12.0, 0.0], [-3.0, 4.0], [2.0, 2.0], [1.0, 1.0]])
    a = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    b = np.array([[10.0, 0.0], [10.0, 0.0], [10.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    # interior foot, beyond the end, before the start, degenerate segment, on the segment
    np.testing.assert_allclose(point_segment_distance(p, a, b), [3.0, 2.0, 5.0, math.sqrt(2.0), 0.0], atol=1e-12)


def test_point_segment_distance_matches_python_loop():
    rng = np.random.default_rng(11)
    p, a, b = (rng.normal(0, 10, (500, 2)) for _ in range(3))
    b[:20] = a[:20]  # degenerate segments
    want = [_py_point_segment(p[i], a[i], b[i]) for i in range(500)]
    np.testing.assert_allclose(point_segment_distance(p, a, b), want, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------- batched == recursive


@pytest.mark.parametrize("epsilon", [0.0, 0.05, 0.5, 2.0, 10.0])
def test_rdp_keep_equals_reference_per_polyline(epsilon):
    rng = np.random.default_rng(int(epsilon * 100) + 1)
    polys = _batch(rng, 160)
    points, starts = _stack(polys)
    keep = rdp_keep(points, starts, epsilon)
    want = np.concatenate([rdp_reference(p, epsilon) for p in polys])
    assert keep.dtype == bool and keep.shape == (points.shape[0],)
    np.testing.assert_array_equal(keep, want)
    # First and last point of every polyline are always kept.
    ends = np.roll(starts, -1)
    ends[-1] = True
    assert keep[starts].all() and keep[ends].all()


def test_rdp_keep_float32_input_and_edge_cases():
    rng = np.random.default_rng(2)
    polys = _batch(rng, 40)
    points, starts = _stack(polys)
    want = np.concatenate([rdp_reference(p.astype(np.float32).astype(np.float64), 0.3) for p in polys])
    np.testing.assert_array_equal(rdp_keep(points.astype(np.float32), starts, 0.3), want)
    assert rdp_keep(np.zeros((0, 2)), np.zeros(0, bool), 1.0).shape == (0,)
    np.testing.assert_array_equal(rdp_keep(np.zeros((1, 2)), np.ones(1, bool), 1.0), [True])
    with pytest.raises(ValueError):
        rdp_keep(np.zeros((3, 2)), np.array([False, True, False]), 1.0)


def test_rdp_hand_fixture_multi_level():
    pts = np.array([[0.0, 0.0], [1.0, 5.0], [2.0, 0.0], [3.0, 0.2], [4.0, 0.0]])
    # d to (0,0)-(4,0): 5, 0, 0.2 -> keep 1; then (1,5)-(4,0): (2,0) at ~1.715 -> keep 2; (3,0.2) 0.2 -> drop.
    want = [True, True, True, False, True]
    np.testing.assert_array_equal(rdp_keep(pts, np.array([True, False, False, False, False]), 1.0), want)
    np.testing.assert_array_equal(rdp_reference(pts, 1.0), want)


# ------------------------------------------------------------------------------------ shapely


@pytest.mark.parametrize("epsilon", [0.01, 0.3, 1.0, 3.0, 20.0])
def test_rdp_matches_shapely_simplify(epsilon):
    rng = np.random.default_rng(int(epsilon * 1000))
    polys = []
    for _ in range(80):
        n = int(rng.integers(2, 61))
        p = _random_polyline(rng, n, "walk")
        assert len({tuple(q) for q in p.tolist()}) == n  # distinct points
        polys.append(p)
    points, starts = _stack(polys)
    keep = rdp_keep(points, starts, epsilon)
    poly_id = np.cumsum(starts) - 1
    for i, p in enumerate(polys):
        ours = points[(poly_id == i) & keep]
        geos = np.asarray(LineString(p).simplify(epsilon, preserve_topology=False).coords)
        np.testing.assert_array_equal(ours, geos, err_msg=f"polyline {i}, epsilon {epsilon}")


# -------------------------------------------------------------------------------- hand cases


def test_straight_line_keeps_only_endpoints():
    x = np.array([0.0, 0.5, 1.25, 3.0, 4.0, 7.5, 10.0])
    for pts in (np.stack([x, np.zeros_like(x)], 1), np.stack([x, 2.0 * x + 1.0], 1), np.stack([x, x], 1)):
        starts = np.zeros(len(pts), bool)
        starts[0] = True
        keep = rdp_keep(pts, starts, 1e-9)
        np.testing.assert_array_equal(keep, [True] + [False] * (len(pts) - 2) + [True])


def test_collinear_point_beyond_the_end_uses_segment_distance():
    # (12, 0) lies on the line through (0,0)-(10,0) but is 2 m from the segment.
    pts = np.array([[0.0, 0.0], [5.0, 0.0], [12.0, 0.0], [10.0, 0.0]])
    starts = np.array([True, False, False, False])
    np.testing.assert_array_equal(rdp_keep(pts, starts, 1.9), [True, False, True, True])
    np.testing.assert_array_equal(rdp_keep(pts, starts, 2.0), [True, False, False, True])  # exactly eps: dropped


def test_point_at_exactly_epsilon_is_dropped():
    pts = np.array([[0.0, 0.0], [5.0, 3.0], [10.0, 0.0]])
    starts = np.array([True, False, False])
    np.testing.assert_array_equal(rdp_keep(pts, starts, 3.0), [True, False, True])
    np.testing.assert_array_equal(rdp_keep(pts, starts, 2.999), [True, True, True])
    np.testing.assert_array_equal(rdp_reference(pts, 3.0), [True, False, True])


def test_closed_loop_keeps_far_points():
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 0.0]])
    starts = np.array([True, False, False, False, False])
    # Against the degenerate segment (0,0)-(0,0) the corners are 4, 4*sqrt(2), 4 away: (4,4) splits;
    # then (4,0) and (0,4) are 2*sqrt(2) from the diagonals.
    np.testing.assert_array_equal(rdp_keep(square, starts, 1.0), [True, True, True, True, True])
    np.testing.assert_array_equal(rdp_keep(square, starts, 5.0), [True, False, True, False, True])
    np.testing.assert_array_equal(rdp_keep(square, starts, 6.0), [True, False, False, False, True])
    np.testing.assert_array_equal(rdp_reference(square, 5.0), [True, False, True, False, True])


def test_ties_keep_the_lowest_index():
    # (1,1) and (3,1) are both exactly 1 m from (0,0)-(5,0). Splitting at (1,1) leaves (3,1) 0.485 m
    # from (1,1)-(5,0) (dropped at 0.55); splitting at (3,1) would leave (1,1) 0.632 m away (kept).
    pts = np.array([[0.0, 0.0], [1.0, 1.0], [3.0, 1.0], [5.0, 0.0]])
    starts = np.array([True, False, False, False])
    assert (
        _py_point_segment((3.0, 1.0), (1.0, 1.0), (5.0, 0.0))
        < 0.55
        < _py_point_segment((1.0, 1.0), (0.0, 0.0), (3.0, 1.0))
    )
    want = [True, True, False, True]
    np.testing.assert_array_equal(rdp_keep(pts, starts, 0.55), want)
    np.testing.assert_array_equal(rdp_reference(pts, 0.55), want)
    geos = np.asarray(LineString(pts).simplify(0.55, preserve_topology=False).coords)
    np.testing.assert_array_equal(geos, pts[want])


# ----------------------------------------------------------------------------------- segments


def _seg_reference(polys: list[np.ndarray], epsilon: float, max_length: float):
    """Plain loop: RDP each polyline, one rectangle per kept pair, cut into the fewest equal pieces."""
    rows = []
    for pi, p in enumerate(polys):
        k = p[rdp_reference(p, epsilon)]
        pairs = [(k[0], k[0])] if len(p) == 1 else list(itertools.pairwise(k))
        for a, b in pairs:
            length = math.hypot(b[0] - a[0], b[1] - a[1])
            n = 1
            if max_length > 0:
                while length / n > max_length * (1 + 1e-9):
                    n += 1
            yaw = math.atan2(b[1] - a[1], b[0] - a[0])
            for q in range(n):
                frac = (q + 0.5) / n
                rows.append((a[0] + frac * (b[0] - a[0]), a[1] + frac * (b[1] - a[1]), length / n, yaw, pi))
    return np.array(rows, dtype=np.float64).reshape(-1, 5)


def _check_segments(segs, ref):
    assert len(segs) == ref.shape[0]
    for arr in (segs.x, segs.y, segs.length, segs.yaw):
        assert arr.dtype == np.float32
    assert segs.polyline.dtype == np.int64
    np.testing.assert_allclose(segs.x, ref[:, 0], rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(segs.y, ref[:, 1], rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(segs.length, ref[:, 2], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(segs.yaw, ref[:, 3], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(segs.polyline, ref[:, 4].astype(np.int64))


def test_segments_hand_fixture_without_cutting():
    pts = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 10.0], [-2.0, 10.0]])
    segs = polyline_segments(pts, np.array([True, False, False, False]), 0.0, 0.0)
    np.testing.assert_allclose(segs.x, [1.5, 3.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(segs.y, [2.0, 7.0, 10.0], atol=1e-6)
    np.testing.assert_allclose(segs.length, [5.0, 6.0, 5.0], atol=1e-6)
    np.testing.assert_allclose(segs.yaw, [math.atan2(4, 3), math.pi / 2, math.pi], atol=1e-6)
    np.testing.assert_array_equal(segs.polyline, [0, 0, 0])


def test_segments_cut_into_equal_pieces():
    pts = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 10.0], [-2.0, 10.0], [-2.0, 11.0]])
    segs = polyline_segments(pts, np.array([True, False, False, False, False]), 0.0, 2.0)
    # 5 m -> 3 x 5/3; 6 m -> exactly 3 x 2 (no extra piece); 5 m -> 3 x 5/3; 1 m -> 1 piece.
    np.testing.assert_allclose(segs.length, [5 / 3] * 3 + [2.0] * 3 + [5 / 3] * 3 + [1.0], rtol=1e-6)
    np.testing.assert_allclose(segs.x[:3], [0.5, 1.5, 2.5], atol=1e-6)
    np.testing.assert_allclose(segs.y[:3], [2 / 3, 2.0, 10 / 3], atol=1e-6)
    np.testing.assert_allclose(segs.y[3:6], [5.0, 7.0, 9.0], atol=1e-6)
    np.testing.assert_allclose(segs.x[6:9], [3 - 5 / 6, 3 - 2.5, 3 - 25 / 6], atol=1e-6)
    np.testing.assert_allclose(segs.yaw[3:6], [math.pi / 2] * 3, atol=1e-6)
    np.testing.assert_allclose(segs.yaw[9], math.pi / 2, atol=1e-6)


@pytest.mark.parametrize("max_length", [0.0, 0.7, 3.0, 10.0])
def test_segments_match_loop_reference(max_length):
    rng = np.random.default_rng(int(max_length * 10) + 3)
    polys = _batch(rng, 60)
    polys.insert(7, np.array([[5.0, -3.0]]))  # single-point polylines in the middle and at the end
    polys.append(np.array([[-1.0, 2.0]]))
    points, starts = _stack(polys)
    segs = polyline_segments(points, starts, 0.4, max_length)
    ref = _seg_reference(polys, 0.4, max_length)
    _check_segments(segs, ref)
    assert set(segs.polyline.tolist()) == set(range(len(polys)))
    assert np.all(np.diff(segs.polyline) >= 0)


@pytest.mark.parametrize("max_length", [0.5, 1.0, 4.0])
def test_segment_pieces_properties(max_length):
    rng = np.random.default_rng(99)
    polys = _batch(rng, 30)
    points, starts = _stack(polys)
    whole = polyline_segments(points, starts, 0.2, 0.0)
    cut = polyline_segments(points, starts, 0.2, max_length)
    assert np.all(cut.length <= max_length * (1 + 1e-5))
    # Group the pieces back onto their whole segment: consecutive equal (polyline, yaw) with equal lengths.
    j = 0
    for i in range(len(whole)):
        total = float(whole.length[i])
        n = max(1, math.ceil(total / max_length - 1e-6))
        pieces = cut.length[j : j + n]
        assert np.all(cut.polyline[j : j + n] == whole.polyline[i])
        np.testing.assert_allclose(pieces, total / n, rtol=1e-5, atol=1e-6)  # equal pieces
        np.testing.assert_allclose(pieces.sum(dtype=np.float64), total, rtol=1e-5, atol=1e-5)
        if n > 1:
            assert total / (n - 1) > max_length  # fewest pieces
        # Piece centres are evenly spaced along the segment around its centre.
        np.testing.assert_allclose(cut.x[j : j + n].mean(dtype=np.float64), whole.x[i], atol=1e-3)
        np.testing.assert_allclose(cut.y[j : j + n].mean(dtype=np.float64), whole.y[i], atol=1e-3)
        j += n
    assert j == len(cut)


def test_single_point_polyline_is_one_zero_length_segment():
    segs = polyline_segments(np.array([[3.0, -4.0]]), np.array([True]), 0.5, 10.0)
    assert len(segs) == 1
    assert (float(segs.x[0]), float(segs.y[0]), float(segs.length[0])) == (3.0, -4.0, 0.0)
    assert segs.polyline.tolist() == [0]


def test_polyline_index_maps_segments_to_sources():
    pts = np.array([[0, 0], [1, 0], [2, 0], [9, 9], [0, 5], [0, 8], [0, 9], [4, 4]], dtype=np.float64)
    ids = np.array([10, 10, 10, 11, 12, 12, 12, 13])
    starts = run_starts(ids)
    np.testing.assert_array_equal(starts, [True, False, False, True, True, False, False, True])
    segs = polyline_segments(pts, starts, 0.1, 0.0)
    # poly 0: (0,0)-(2,0); poly 1: single point; poly 2: (0,5)-(0,9); poly 3: single point.
    np.testing.assert_array_equal(segs.polyline, [0, 1, 2, 3])
    np.testing.assert_allclose(segs.x, [1.0, 9.0, 0.0, 4.0])
    np.testing.assert_allclose(segs.y, [0.0, 9.0, 7.0, 4.0])
    np.testing.assert_allclose(segs.length, [2.0, 0.0, 4.0, 0.0])


def test_empty_input_gives_no_segments():
    segs = polyline_segments(np.zeros((0, 2)), np.zeros(0, bool), 0.5, 10.0)
    assert len(segs) == 0 and segs.polyline.dtype == np.int64
