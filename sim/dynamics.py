"""Waymax-compatible dynamics models (SPEC §2), as pure batched torch functions.

Every function takes tensors of any leading shape (...,), e.g. (B, A) for all objects of a batch
or (B,) for the SDC alone, and returns tensors of the same leading shape. Units: m, s, rad, m/s.

Bicycle (InvertibleBicycleModel), action (a [m/s²], κ [1/m]) clipped to [-6, 6] x [-0.3, 0.3]:
    v = |(vx, vy)|
    x' = x + vx·dt + ½·a·cos(yaw)·dt²      y' = y + vy·dt + ½·a·sin(yaw)·dt²
    yaw' = wrap(yaw + κ·(v·dt + ½·a·dt²))  v' = v + a·dt      (vx', vy') = v'·(cos yaw', sin yaw')
Delta-local waypoints, action (Δx, Δy, Δyaw) in the object's frame at t:
    (x', y') = (x, y) + R(yaw)·(Δx, Δy)    yaw' = wrap(yaw + Δyaw)    (vx', vy') = ((x', y') − (x, y)) / dt
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from sim.choices import MAX_ACCEL, MAX_CURVATURE, MAX_DELTA_XY
from sim.scenario import DT

SPEED_LIMIT = 0.6  # m/s: below it the heading comes from the box and the curvature is 0


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Radians wrapped to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


@dataclass(frozen=True)
class KinematicState:
    """The part of an object's state that dynamics change; tensors of one leading shape (...)."""

    x: torch.Tensor  # (...) m
    y: torch.Tensor  # (...) m
    yaw: torch.Tensor  # (...) rad
    vx: torch.Tensor  # (...) m/s
    vy: torch.Tensor  # (...) m/s

    @property
    def speed(self) -> torch.Tensor:
        return torch.hypot(self.vx, self.vy)


# --------------------------------------------------------------------------- bicycle


def clip_bicycle(action: torch.Tensor) -> torch.Tensor:
    """(..., 2) (a, κ) clipped to the action range."""
    bound = action.new_tensor([MAX_ACCEL, MAX_CURVATURE])
    return torch.maximum(torch.minimum(action, bound), -bound)


def bicycle_forward(s: KinematicState, action: torch.Tensor, dt: float = DT) -> KinematicState:
    """One bicycle step. action: (..., 2) (a, κ), clipped here."""
    a, kappa = clip_bicycle(action).unbind(-1)
    v = s.speed
    cos, sin = torch.cos(s.yaw), torch.sin(s.yaw)
    x = s.x + s.vx * dt + 0.5 * a * cos * dt**2
    y = s.y + s.vy * dt + 0.5 * a * sin * dt**2
    yaw = wrap_angle(s.yaw + kappa * (v * dt + 0.5 * a * dt**2))
    v_new = v + a * dt
    return KinematicState(x, y, yaw, v_new * torch.cos(yaw), v_new * torch.sin(yaw))


def bicycle_inverse(
    s: KinematicState,
    nxt: KinematicState,
    valid: torch.Tensor,
    nxt_valid: torch.Tensor,
    dt: float = DT,
    clip: bool = True,
) -> torch.Tensor:
    """Action (..., 2) that takes state `s` towards the logged next state `nxt` (expert actions).

    a = (v' − v)/dt; the next heading is atan2(vy', vx') unless v' ≤ 0.6 m/s (then nxt.yaw, the
    box yaw); κ = wrap(yaw' − yaw)/(v·dt + ½·a·dt²), 0 when v < 0.6 or v' < 0.6; 0 where either
    step is invalid; clipped to the action range (unless clip=False: kinematic infeasibility).
    """
    v, v_next = s.speed, nxt.speed
    a = (v_next - v) / dt
    yaw_next = torch.where(v_next <= SPEED_LIMIT, nxt.yaw, torch.atan2(nxt.vy, nxt.vx))
    arc = v * dt + 0.5 * a * dt**2
    moving = (v >= SPEED_LIMIT) & (v_next >= SPEED_LIMIT)
    safe_arc = torch.where(moving & (arc.abs() > 1e-6), arc, torch.ones_like(arc))
    kappa = torch.where(moving, wrap_angle(yaw_next - s.yaw) / safe_arc, torch.zeros_like(arc))
    both = valid & nxt_valid
    action = torch.stack([torch.where(both, a, 0.0), torch.where(both, kappa, 0.0)], dim=-1)
    return clip_bicycle(action) if clip else action


# --------------------------------------------------------------------------- delta waypoints


def clip_delta(action: torch.Tensor) -> torch.Tensor:
    """(..., 3) (Δx, Δy, Δyaw): Δx, Δy clipped to ±6 m, Δyaw wrapped."""
    xy = action[..., :2].clamp(-MAX_DELTA_XY, MAX_DELTA_XY)
    return torch.cat([xy, wrap_angle(action[..., 2:3])], dim=-1)


def delta_forward(s: KinematicState, action: torch.Tensor, dt: float = DT) -> KinematicState:
    """One delta-local step. action: (..., 3) in the object's frame at t, clipped here."""
    dx, dy, dyaw = clip_delta(action).unbind(-1)
    cos, sin = torch.cos(s.yaw), torch.sin(s.yaw)
    wx = cos * dx - sin * dy  # world-frame displacement
    wy = sin * dx + cos * dy
    return KinematicState(s.x + wx, s.y + wy, wrap_angle(s.yaw + dyaw), wx / dt, wy / dt)


def delta_inverse(s: KinematicState, nxt: KinematicState, valid: torch.Tensor, nxt_valid: torch.Tensor) -> torch.Tensor:
    """Action (..., 3): the logged displacement to `nxt` in the frame of `s`; 0 where invalid."""
    wx, wy = nxt.x - s.x, nxt.y - s.y
    cos, sin = torch.cos(s.yaw), torch.sin(s.yaw)
    dx = cos * wx + sin * wy  # R(-yaw) · (wx, wy)
    dy = -sin * wx + cos * wy
    dyaw = wrap_angle(nxt.yaw - s.yaw)
    both = (valid & nxt_valid).unsqueeze(-1)
    return torch.where(both, clip_delta(torch.stack([dx, dy, dyaw], dim=-1)), 0.0)
