"""Per-step metrics that need no map search (SPEC §2): kinematic infeasibility, log divergence,
wrong-way. Pure batched functions over any leading shape (...).

Overlap is in sim/overlap.py, offroad in sim/offroad.py, progress in sim/route_progress.py.
"""

from __future__ import annotations

import torch

from sim.dynamics import KinematicState, bicycle_inverse, wrap_angle
from sim.scenario import DT

MAX_FEASIBLE_ACCEL = 10.4  # m/s²
MAX_FEASIBLE_CURVATURE = 0.3  # 1/m
WRONG_WAY_YAW = 1.0  # rad, paper's Δyaw
WRONG_WAY_DISTANCE = 3.5  # m, paper's Δdis


def kinematic_infeasibility(prev: KinematicState, cur: KinematicState, prev_valid, cur_valid, dt: float = DT):
    """(...) bool: the unclipped inverse bicycle action of prev -> cur has |a| > 10.4 m/s² or |κ| > 0.3 1/m."""
    a, kappa = bicycle_inverse(prev, cur, prev_valid, cur_valid, dt=dt, clip=False).unbind(-1)
    return (a.abs() > MAX_FEASIBLE_ACCEL) | (kappa.abs() > MAX_FEASIBLE_CURVATURE)


def log_divergence(xy_sim: torch.Tensor, xy_log: torch.Tensor) -> torch.Tensor:
    """(...) ‖xy_sim − xy_log‖ [m] for xy (..., 2) at the same step."""
    return torch.linalg.vector_norm(xy_sim - xy_log, dim=-1)


def wrong_way(xy: torch.Tensor, yaw: torch.Tensor, log_xy: torch.Tensor, log_yaw: torch.Tensor, log_valid):
    """(B,) bool: the ego is wrong-way w.r.t. its closest logged point (over all valid steps).

    xy (B, 2), yaw (B,); log_xy (B, T, 2), log_yaw (B, T), log_valid (B, T). Flagged when the yaw
    difference to the closest log point exceeds 1 rad or its distance exceeds 3.5 m.
    """
    dist = torch.linalg.vector_norm(log_xy - xy[:, None, :], dim=-1).masked_fill(~log_valid, float("inf"))
    best, idx = dist.min(dim=1)
    yaw_diff = wrap_angle(yaw - torch.gather(log_yaw, 1, idx[:, None])[:, 0]).abs()
    return (yaw_diff > WRONG_WAY_YAW) | (best > WRONG_WAY_DISTANCE)
