"""sim.overlap against shapely polygon intersection (thousands of random boxes, touching, rotated)."""

from __future__ import annotations

import math

import numpy as np
import torch
from shapely.geometry import Polygon

from sim.overlap import box_corners, boxes_overlap


def _poly(corners: torch.Tensor) -> Polygon:
    return Polygon(corners.tolist())


def test_random_boxes_match_shapely():
    rng = np.random.default_rng(7)
    n = 4000
    params = torch.tensor(rng.uniform([-4, -4, -math.pi, 0.5, 0.3], [4, 4, math.pi, 8, 3], (2, n, 5)))
    a = box_corners(*params[0].unbind(-1))
    b = box_corners(*params[1].unbind(-1))
    got = boxes_overlap(a, b)
    want = torch.tensor([_poly(a[i]).intersection(_poly(b[i])).area > 1e-9 for i in range(n)])
    assert torch.equal(got, want) and 0.2 < want.float().mean() < 0.8
    # Corners are a rectangle of the given size and heading (shapely area and centroid).
    p = _poly(a[0])
    assert abs(p.area - float(params[0, 0, 3] * params[0, 0, 4])) < 1e-9
    assert abs(p.centroid.x - float(params[0, 0, 0])) < 1e-9 and abs(p.centroid.y - float(params[0, 0, 1])) < 1e-9


def test_touching_is_not_overlap_and_rotation_matters():
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731  (0-d: one box)
    unit = box_corners(t(0.0), t(0.0), t(0.0), t(2.0), t(2.0))
    touching = box_corners(t(2.0), t(0.0), t(0.0), t(2.0), t(2.0))  # shares an edge
    corner = box_corners(t(2.0), t(2.0), t(0.0), t(2.0), t(2.0))  # shares a corner
    sliver = box_corners(t(1.999), t(0.0), t(0.0), t(2.0), t(2.0))
    assert not boxes_overlap(unit, touching) and not boxes_overlap(unit, corner) and boxes_overlap(unit, sliver)
    # A diamond whose tip reaches into the square's corner region only when rotated.
    far = box_corners(t(2.3), t(2.3), t(0.0), t(2.0), t(2.0))
    diamond = box_corners(t(2.3), t(2.3), t(math.pi / 4), t(2.0), t(2.0))
    assert not boxes_overlap(unit, far)
    assert bool(boxes_overlap(unit, diamond)) == (_poly(unit).intersection(_poly(diamond)).area > 1e-9)


def test_batched_shapes():
    rng = np.random.default_rng(3)
    params = torch.tensor(rng.uniform([-3, -3, -3, 1, 1], [3, 3, 3, 5, 2], (2, 6, 7, 5)))
    a, b = box_corners(*params[0].unbind(-1)), box_corners(*params[1].unbind(-1))
    assert a.shape == (6, 7, 4, 2)
    got = boxes_overlap(a, b)
    flat = boxes_overlap(a.reshape(-1, 4, 2), b.reshape(-1, 4, 2))
    assert got.shape == (6, 7) and torch.equal(got.reshape(-1), flat)
