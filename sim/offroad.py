"""Offroad: signed distance of box corners to the road edge (SPEC §2), batched torch.

For each query point q (a box corner): the nearest valid road-edge point p_i (types 15/16),
"nearest" measured as ‖(dx, dy, z_weight·dz)‖ (so an overpass edge does not capture a point
below it). The returned magnitude is the plain 2-D distance ‖q_xy − p_i,xy‖, as Waymax returns
it (the z weight only chooses the point). The sign is that of the 2-D cross product
cross(q − p_i, dir_i), or of cross(q − p_i, dir_{i−1}) when the previous point belongs to the
same polyline and gives a smaller cross product (this covers polyline ends, whose dir is 0, and
convex corners); a cross product of exactly 0 gives 0. Drivable area lies to the left of a road
edge, so a positive signed distance is offroad. A box is offroad iff any corner's signed
distance is > 0. These are Waymax's conventions, tested against its offroad flags on the shared
WOMD sample (tests/test_waymax_reference.py).

Fixture (SPEC): one edge point (0, 0, 0) with dir (0, 1, 0); a point at (3, 3) has signed
distance +4.2426405, one at (−1.2, 0.2) −1.2165525.
"""

from __future__ import annotations

import torch

from sim.scenario import ROAD_EDGE_TYPES

Z_WEIGHT = 2.0  # dz counts double in the nearest-point distance (ecd reading of "z weight 2")


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def signed_distance(
    query: torch.Tensor,
    edge_xyz: torch.Tensor,
    edge_dir: torch.Tensor,
    edge_valid: torch.Tensor,
    prev_same: torch.Tensor,
    z_weight: float = Z_WEIGHT,
) -> torch.Tensor:
    """Signed distance [m] of query points to the road edge.

    query: (B, Q, 3) points; edge_xyz, edge_dir: (B, E, 3); edge_valid: (B, E) bool (road-edge
    points only); prev_same: (B, E) bool, point e−1 is valid and on the same polyline as e.
    Returns (B, Q); -inf where a scenario has no road-edge point (never offroad).
    """
    scale = query.new_tensor([1.0, 1.0, z_weight])
    diff = (query[:, :, None, :] - edge_xyz[:, None, :, :]) * scale  # (B, Q, E, 3)
    dist2 = (diff * diff).sum(-1).masked_fill(~edge_valid[:, None, :], float("inf"))
    best, idx = dist2.min(dim=-1)  # (B, Q)
    gather = lambda t: torch.gather(t, 1, idx[..., None].expand(-1, -1, t.shape[-1]))  # noqa: E731
    p, d = gather(edge_xyz), gather(edge_dir)  # (B, Q, 3)
    prev_idx = (idx - 1).clamp(min=0)
    d_prev = torch.gather(edge_dir, 1, prev_idx[..., None].expand(-1, -1, 3))
    has_prev = torch.gather(prev_same, 1, idx) & (idx > 0)
    return _signed_magnitude(query, p, d, d_prev, has_prev, best)


def _signed_magnitude(query, p, d, d_prev, has_prev, best_scaled2) -> torch.Tensor:
    """(B, Q) signed 2-D distance of query (B, Q, 3) to its nearest edge point p (B, Q, 3) with
    direction d and previous direction d_prev (used where has_prev (B, Q)); -inf where the
    z-weighted squared distance best_scaled2 is inf (no road-edge point)."""
    to_query = query[..., :2] - p[..., :2]  # (B, Q, 2)
    cross = _cross(to_query, d)
    cross_prev = _cross(to_query, d_prev)
    cross = torch.where(has_prev & (cross_prev < cross), cross_prev, cross)
    magnitude = torch.linalg.vector_norm(to_query, dim=-1)
    return torch.where(torch.isinf(best_scaled2), best_scaled2.new_tensor(float("-inf")), torch.sign(cross) * magnitude)


def offroad(corners: torch.Tensor, corner_z: torch.Tensor, edge_xyz, edge_dir, edge_valid, prev_same) -> torch.Tensor:
    """(B, N) bool: any of the 4 corners (B, N, 4, 2) (at height corner_z (B, N)) is offroad."""
    b, n = corners.shape[:2]
    z = corner_z[:, :, None, None].expand(b, n, 4, 1)
    query = torch.cat([corners, z], dim=-1).reshape(b, n * 4, 3)
    sd = signed_distance(query, edge_xyz, edge_dir, edge_valid, prev_same)
    return (sd.reshape(b, n, 4) > 0).any(-1)


def road_edge_mask(rg_type: torch.Tensor, rg_id: torch.Tensor, rg_valid: torch.Tensor):
    """(edge_valid, prev_same) (B, R) for a roadgraph: points of types 15/16, and whether the
    previous point is a valid road-edge point of the same polyline."""
    edge = rg_valid & torch.isin(rg_type, rg_type.new_tensor(ROAD_EDGE_TYPES))
    prev_same = torch.zeros_like(edge)
    prev_same[:, 1:] = edge[:, 1:] & edge[:, :-1] & (rg_id[:, 1:] == rg_id[:, :-1])
    return edge, prev_same
