"""The road-edge cache gives exactly the exhaustive offroad answer, including across refreshes."""

from __future__ import annotations

import numpy as np
import shapely
import torch
from shapely.geometry import Polygon
from test_offroad import _edge_points

from pipeline.store.loader import ScenarioStore
from sim.edges import RoadEdges, build_cache, cached_signed_distance, exhaustive_signed_distance
from sim.offroad import road_edge_mask, signed_distance


def _random_layout(rng) -> tuple[np.ndarray, np.ndarray]:
    parts = [shapely.box(*sorted(rng.uniform(-80, 80, 2)), *sorted(rng.uniform(-80, 80, 2))) for _ in range(4)]
    road = shapely.unary_union([p.buffer(5, join_style=2) for p in parts])
    if road.geom_type != "Polygon":
        road = max(road.geoms, key=lambda g: g.area)
    return _edge_points(Polygon(road.exterior))


def _edges_of(xyz_list, dir_list) -> tuple[RoadEdges, torch.Tensor, torch.Tensor, torch.Tensor]:
    """RoadEdges of B layouts (padded), plus the raw (xyz, dir, valid, prev_same) for sim/offroad."""
    width = max(len(x) for x in xyz_list)
    b = len(xyz_list)
    xyz = torch.zeros(b, width, 3, dtype=torch.float64)
    d = torch.zeros(b, width, 3, dtype=torch.float64)
    valid = torch.zeros(b, width, dtype=torch.bool)
    for i, (x, y) in enumerate(zip(xyz_list, dir_list, strict=True)):
        xyz[i, : len(x)], d[i, : len(x)], valid[i, : len(x)] = torch.tensor(x), torch.tensor(y), True
    from sim.scenario import RoadGraph

    rg = RoadGraph(xyz, d, torch.full((b, width), 15), torch.zeros(b, width, dtype=torch.long), valid)
    ev, prev = road_edge_mask(rg.type, rg.id, rg.valid)
    return RoadEdges.from_roadgraph(rg), xyz, d, (ev, prev)


def test_cache_equals_exhaustive_along_long_random_paths():
    rng = np.random.default_rng(0)
    layouts = [_random_layout(rng) for _ in range(3)]
    edges, xyz, d, (ev, prev) = _edges_of([x for x, _ in layouts], [y for _, y in layouts])
    b = len(layouts)
    pos = torch.tensor(rng.uniform(-40, 40, (b, 3)))
    pos[:, 2] = 0
    cache = build_cache(edges, pos, size=64)
    assert torch.isfinite(cache.radius).all()  # small cache: refreshes must happen
    refreshes = 0
    for _ in range(120):
        pos[:, :2] += torch.tensor(rng.normal(0, 2.0, (b, 2)))
        query = pos[:, None, :] + torch.tensor(rng.uniform(-3, 3, (b, 8, 3))) * torch.tensor([1.0, 1.0, 0.0])
        got, new_cache = cached_signed_distance(cache, edges, query, pos, size=64)
        refreshes += int((new_cache.centre != cache.centre).any(-1).sum())
        cache = new_cache
        want = signed_distance(query, xyz, d, ev, prev)  # sim/offroad.py's exhaustive reference
        assert torch.equal(got, want)
        assert torch.equal(exhaustive_signed_distance(query, edges), want)
    assert refreshes > 10


def test_cache_on_the_real_sample(womd_store):
    sc = ScenarioStore(womd_store).load("val", ScenarioStore(womd_store).ids("val"))
    edges = RoadEdges.from_roadgraph(sc.roadgraph)
    ev, prev = road_edge_mask(sc.roadgraph.type, sc.roadgraph.id, sc.roadgraph.valid)
    sdc = sc.objects.sdc_index[0]
    rng = np.random.default_rng(1)
    start = sc.log.xyz[0, sdc, 10][None]
    cache = build_cache(edges, start, size=256)
    for t in range(10, 91):
        centre = sc.log.xyz[0, sdc, t][None]
        query = centre[:, None] + torch.tensor(rng.uniform(-4, 4, (1, 16, 3)), dtype=torch.float32) * torch.tensor(
            [1.0, 1.0, 0.2]
        )
        got, cache = cached_signed_distance(cache, edges, query, centre, size=256)
        want = signed_distance(query, sc.roadgraph.xyz, sc.roadgraph.dir, ev, prev)
        assert torch.equal(got, want)
