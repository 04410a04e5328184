"""Road-edge point cache: offroad queries against a few hundred nearby points, provably exact.

Scanning every road-edge point of a scenario (thousands) for every box corner at every step is
what makes naive simulators slow. Instead, each scenario keeps the K road-edge points nearest to
a cache centre c (the SDC at the last refresh), with R = the distance of the K-th point
(R = inf when the scenario has at most K edge points: the cache then holds all of them).

Exactness certificate: every point outside the cache is at distance >= R from c, so for a query q
with nearest cached distance d, any outside point p has |q - p| >= R - |q - c| >= d whenever
|q - c| + d <= R. Queries that satisfy it get exactly the exhaustive answer (ties aside); for the
scenarios where some query does not, the cache is rebuilt around the new centre and the query is
answered exhaustively. The certificate uses the metric that chooses the nearest point (dz
weighted, sim/offroad.py), which is a norm, so the triangle inequality holds; the returned
magnitude is the 2-D distance to that point, as in sim/offroad.py. The previous point's direction
(for the sign rule) is cached with each point.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sim.offroad import Z_WEIGHT, _signed_magnitude, road_edge_mask
from sim.scenario import RoadGraph, _TensorTree

DEFAULT_CACHE_SIZE = 512  # road-edge points per scenario (0.5 m spacing: ~100 m of edge around the SDC)


@dataclass(frozen=True)
class RoadEdges(_TensorTree):
    """All road-edge points (types 15/16) of B scenarios, compacted to the front."""

    xyz: torch.Tensor  # (B, E, 3) [m]
    dir: torch.Tensor  # (B, E, 3)
    prev_dir: torch.Tensor  # (B, E, 3): direction at the previous point (of the same polyline where has_prev)
    has_prev: torch.Tensor  # (B, E) bool
    valid: torch.Tensor  # (B, E) bool

    @classmethod
    def from_roadgraph(cls, rg: RoadGraph) -> RoadEdges:
        edge, prev_same = road_edge_mask(rg.type, rg.id, rg.valid)
        b = edge.shape[0]
        prev_dir = torch.cat([rg.dir[:, :1], rg.dir[:, :-1]], dim=1)
        count = edge.sum(dim=1)
        width = max(int(count.max()) if b else 0, 1)
        order = torch.argsort((~edge).to(torch.int8), dim=1, stable=True)[:, :width]  # edge points first
        take3 = lambda t: torch.gather(t, 1, order[..., None].expand(-1, -1, 3))  # noqa: E731
        take = lambda t: torch.gather(t, 1, order)  # noqa: E731
        return cls(take3(rg.xyz), take3(rg.dir), take3(prev_dir), take(prev_same), take(edge))

    def select(self, rows: torch.Tensor) -> RoadEdges:
        return RoadEdges(*(getattr(self, f)[rows] for f in ("xyz", "dir", "prev_dir", "has_prev", "valid")))


@dataclass(frozen=True)
class EdgeCache(_TensorTree):
    """The K road-edge points nearest to `centre`, per scenario."""

    centre: torch.Tensor  # (B, 3) [m]
    radius: torch.Tensor  # (B,) distance of the nearest point left out, inf if none is [m]
    points: RoadEdges  # (B, K, ...)


def _scaled(v: torch.Tensor, z_weight: float) -> torch.Tensor:
    return v * v.new_tensor([1.0, 1.0, z_weight])


def build_cache(edges: RoadEdges, centre: torch.Tensor, size: int = DEFAULT_CACHE_SIZE, z_weight: float = Z_WEIGHT):
    """EdgeCache of the `size` edge points nearest to centre (B, 3)."""
    e = edges.xyz.shape[1]
    dist = torch.linalg.vector_norm(_scaled(edges.xyz - centre[:, None], z_weight), dim=-1)
    dist = dist.masked_fill(~edges.valid, float("inf"))  # (B, E)
    k = min(size, e)
    near, idx = torch.topk(dist, k, dim=1, largest=False, sorted=True)
    idx, order = torch.sort(idx, dim=1)  # original order: ties resolve as in the exhaustive search
    near = torch.gather(near, 1, order)
    if e > k:
        radius = torch.topk(dist, k + 1, dim=1, largest=False, sorted=True).values[:, k]
    else:
        radius = torch.full_like(centre[:, 0], float("inf"))
    take3 = lambda t: torch.gather(t, 1, idx[..., None].expand(-1, -1, 3))  # noqa: E731
    take = lambda t: torch.gather(t, 1, idx)  # noqa: E731
    pts = RoadEdges(
        take3(edges.xyz),
        take3(edges.dir),
        take3(edges.prev_dir),
        take(edges.has_prev),
        take(edges.valid) & torch.isfinite(near),
    )
    return EdgeCache(centre, radius, pts)


def _signed_distance(query: torch.Tensor, pts: RoadEdges, z_weight: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(signed 2-D distance, z-weighted distance) (B, Q) of query (B, Q, 3) to the points' road edge."""
    diff = _scaled(query[:, :, None, :] - pts.xyz[:, None, :, :], z_weight)  # (B, Q, K, 3)
    dist2 = (diff * diff).sum(-1).masked_fill(~pts.valid[:, None, :], float("inf"))
    best, idx = dist2.min(dim=-1)  # (B, Q)
    gather3 = lambda t: torch.gather(t, 1, idx[..., None].expand(-1, -1, 3))  # noqa: E731
    has_prev = torch.gather(pts.has_prev, 1, idx)
    signed = _signed_magnitude(query, gather3(pts.xyz), gather3(pts.dir), gather3(pts.prev_dir), has_prev, best)
    return signed, best.sqrt()


def exhaustive_signed_distance(query: torch.Tensor, edges: RoadEdges, z_weight: float = Z_WEIGHT) -> torch.Tensor:
    """(B, Q) signed distance against every road-edge point (the reference the cache must equal)."""
    return _signed_distance(query, edges, z_weight)[0]


def cached_signed_distance(
    cache: EdgeCache,
    edges: RoadEdges,
    query: torch.Tensor,
    new_centre: torch.Tensor,
    size: int = DEFAULT_CACHE_SIZE,
    z_weight: float = Z_WEIGHT,
) -> tuple[torch.Tensor, EdgeCache]:
    """Exact signed distance (B, Q) of query (B, Q, 3), and the cache to use from now on.

    Scenarios whose queries fail the certificate get a cache rebuilt around new_centre (B, 3)
    and their distances computed exhaustively. One host sync per call (whether any failed).
    """
    sd, dist = _signed_distance(query, cache.points, z_weight)
    reach = torch.linalg.vector_norm(_scaled(query - cache.centre[:, None], z_weight), dim=-1)
    ok = ((reach + dist) <= cache.radius[:, None]).all(dim=1)  # (B,)
    if bool(ok.all()):
        return sd, cache
    rows = torch.nonzero(~ok)[:, 0]
    sub = edges.select(rows)
    sd = sd.index_put((rows,), exhaustive_signed_distance(query[rows], sub, z_weight))
    fresh = build_cache(sub, new_centre[rows], size, z_weight)
    merged = EdgeCache(
        cache.centre.index_put((rows,), fresh.centre),
        cache.radius.index_put((rows,), fresh.radius),
        RoadEdges(
            *(
                getattr(cache.points, f).index_put((rows,), getattr(fresh.points, f))
                for f in ("xyz", "dir", "prev_dir", "has_prev", "valid")
            )
        ),
    )
    return sd, merged
