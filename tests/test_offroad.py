"""Offroad signed distance: the SPEC fixture and shapely on random boxes and road layouts."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from sim.offroad import offroad, road_edge_mask, signed_distance
from sim.overlap import box_corners


def test_spec_fixture():
    edge = torch.tensor([[[0.0, 0.0, 0.0]]])
    direction = torch.tensor([[[0.0, 1.0, 0.0]]])
    valid = torch.ones(1, 1, dtype=torch.bool)
    prev = torch.zeros(1, 1, dtype=torch.bool)
    q = torch.tensor([[[3.0, 3.0, 0.0], [-1.2, 0.2, 0.0]]])
    sd = signed_distance(q, edge, direction, valid, prev)
    assert sd[0].tolist() == pytest.approx([4.2426405, -1.2165525], abs=1e-6)
    x, y = torch.tensor([[3.0, -1.2]]), torch.tensor([[3.0, 0.2]])
    corners = box_corners(x, y, torch.zeros(1, 2), torch.ones(1, 2), torch.ones(1, 2))  # (1, 2, 4, 2)
    assert offroad(corners, torch.zeros(1, 2), edge, direction, valid, prev)[0].tolist() == [True, False]


def _edge_points(poly: Polygon, spacing: float = 0.5):
    """Road-edge polyline of a polygon's exterior, drivable area on the left, points every spacing."""
    ring = orient(poly, sign=1.0).exterior
    n = max(2, math.ceil(ring.length / spacing))
    pts = np.array([ring.interpolate(d).coords[0] for d in np.linspace(0, ring.length, n + 1)])
    d = np.diff(pts, axis=0)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    dirs = np.concatenate([d, np.zeros((1, 2))])
    xyz = np.concatenate([pts, np.zeros((len(pts), 1))], axis=1)
    return xyz, np.concatenate([dirs, np.zeros((len(pts), 1))], axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_boxes_against_shapely(seed):
    rng = np.random.default_rng(seed)
    # A road layout: a union of random wide rectangles (corners and concave parts included).
    parts = [shapely.box(*sorted(rng.uniform(-40, 40, 2)), *sorted(rng.uniform(-40, 40, 2))) for _ in range(3)]
    parts = [shapely.affinity.rotate(p.buffer(4, join_style=2), rng.uniform(0, 90)) for p in parts]
    road = shapely.unary_union(parts)
    if road.geom_type != "Polygon":
        road = max(road.geoms, key=lambda g: g.area)
    road = Polygon(road.exterior)  # no holes for this test
    xyz, dirs = _edge_points(road)
    e = torch.tensor(xyz)[None]
    d = torch.tensor(dirs)[None]
    rg_type = torch.full((1, len(xyz)), 15)
    rg_id = torch.zeros((1, len(xyz)), dtype=torch.long)
    valid, prev = road_edge_mask(rg_type, rg_id, torch.ones((1, len(xyz)), dtype=torch.bool))
    n = 3000
    x, y = (torch.tensor(rng.uniform(-50, 50, (1, n))) for _ in range(2))
    yaw = torch.tensor(rng.uniform(-math.pi, math.pi, (1, n)))
    length, width = torch.tensor(rng.uniform(1, 6, (1, n))), torch.tensor(rng.uniform(0.5, 2.5, (1, n)))
    corners = box_corners(x, y, yaw, length, width)  # (1, n, 4, 2)
    got = offroad(corners, torch.zeros(1, n, dtype=torch.float64), e, d, valid, prev)[0]
    boundary = road.exterior
    checked = 0
    for i in range(n):
        c = corners[0, i].numpy()
        if min(boundary.distance(shapely.Point(p)) for p in c) < 0.3:
            continue  # within sampling error of the edge
        want = not all(road.covers(shapely.Point(p)) for p in c)
        assert bool(got[i]) == want, (i, c)
        checked += 1
    assert checked > 2000


def test_no_road_edge_is_never_offroad():
    corners = box_corners(*(torch.zeros(1, 1) for _ in range(3)), torch.ones(1, 1), torch.ones(1, 1))
    none = torch.zeros(1, 3, dtype=torch.bool)
    out = offroad(corners, torch.zeros(1, 1), torch.zeros(1, 3, 3), torch.zeros(1, 3, 3), none, none)
    assert not out.any()


def test_magnitude_is_planar_and_z_only_chooses_the_point():
    """Waymax's convention, hand-computed: the z-weighted distance (dz counted twice) picks the
    nearest edge point; the returned magnitude is the 2-D distance to it; a zero cross product
    (a point on the edge's line) gives 0."""
    edge = torch.tensor([[[0.0, 0.0, 1.0], [2.5, 0.0, 2.0]]])  # A (1 m above the queries) and B (2 m)
    direction = torch.tensor([[[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]])
    valid = torch.ones(1, 2, dtype=torch.bool)
    prev = torch.zeros(1, 2, dtype=torch.bool)
    q = torch.tensor([[[3.0, 0.0, 0.0], [0.0, 2.0, 1.0]]])
    # q0: weighted² to A = 9 + 4 = 13, to B = 0.25 + 16 = 16.25 -> A (unweighted 3-D would pick B);
    # magnitude ‖(3, 0)‖ = 3 (not √13), cross((3, 0), (0, 1)) = 3 > 0 -> +3.
    # q1: nearest A, cross((0, 2), (0, 1)) = 0 -> 0.
    sd = signed_distance(q, edge, direction, valid, prev)
    assert sd[0].tolist() == pytest.approx([3.0, 0.0], abs=1e-6)
