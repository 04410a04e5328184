"""IDM route-following agents (SPEC §2, reactive setting), batched over scenarios and objects.

Each controlled object moves along its own logged path (its valid logged xy over t = 0..90 as a
polyline), keeping an arc-length coordinate s and a speed v:
    s* = s0 + max(0, v·T + v·(v − v_lead) / (2·√(a·b)))      (s* = 0 without a lead)
    acc = a·(1 − (v/v0)^δ − (s*/gap)²),  v_new = max(0, v + acc·dt),  s_new = s + (v + v_new)/2·dt
Position is interpolated on the path at s_new, heading from the log (the logged yaw of the path
points, interpolated). At the path's end the object stops (v = 0) and stays valid.

Leads (ecd's concrete reading of "a look-ahead box placed 1..L m ahead"): the union of boxes of
the follower's size centred 1..L m straight ahead, i.e. one box of the follower's width spanning
[1 − len/2, L + len/2] m ahead of its centre. Any other valid object whose current box overlaps it
is a lead; the gap is the distance from the follower's front bumper to the lead's nearest
extent along the follower's heading (clamped to >= 0.1 m); v_lead is the lead's velocity
projected on the follower's heading; with several leads the smallest gap wins.

Lead search first compacts the valid objects to the front of the slot axis (padding slots never
lead or follow), then keeps the pairs that pass a bounding-circle test (necessary for overlap)
and runs the separating-axis test on those alone: exact, and quadratic only in the number of
valid objects, for one cheap distance pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from sim.dynamics import wrap_angle
from sim.overlap import box_corners, boxes_overlap
from sim.scenario import DT, _TensorTree

MIN_GAP = 0.1  # m, keeps (s*/gap)² finite


@dataclass(frozen=True)
class IdmParams:
    """SPEC §2 defaults; lookahead is Waymax's 10 m (known to miss stopped leads)."""

    min_spacing: float = 2.0  # s0 [m]
    time_headway: float = 2.0  # T [s]
    max_accel: float = 2.0  # a [m/s²]
    comfort_decel: float = 4.0  # b [m/s²]
    exponent: float = 4.0  # δ
    desired_speed: float = 30.0  # v0 [m/s]
    lookahead: float = 10.0  # L [m]


def idm_acceleration(v: torch.Tensor, v_lead: torch.Tensor, gap: torch.Tensor, has_lead: torch.Tensor, p: IdmParams):
    """IDM acceleration (...) [m/s²]; v_lead and gap are ignored where has_lead is False."""
    s_star = p.min_spacing + torch.clamp(
        v * p.time_headway + v * (v - v_lead) / (2.0 * math.sqrt(p.max_accel * p.comfort_decel)), min=0.0
    )
    s_star = torch.where(has_lead, s_star, torch.zeros_like(s_star))
    safe_gap = torch.where(has_lead, gap.clamp(min=MIN_GAP), torch.ones_like(gap))
    return p.max_accel * (1.0 - (v / p.desired_speed) ** p.exponent - (s_star / safe_gap) ** 2)


@dataclass(frozen=True)
class Paths(_TensorTree):
    """Logged paths of B x A objects, valid points compacted to the front."""

    xy: torch.Tensor  # (B, A, P, 2) [m]
    yaw: torch.Tensor  # (B, A, P) logged box yaw [rad]
    arc: torch.Tensor  # (B, A, P) cumulative arc length, non-decreasing (padded with the total) [m]
    length: torch.Tensor  # (B, A) total length [m]
    count: torch.Tensor  # (B, A) number of valid points
    time_arc: torch.Tensor  # (B, A, T) arc length of each logged step (0 where invalid) [m]


def build_paths(xy: torch.Tensor, yaw: torch.Tensor, valid: torch.Tensor) -> Paths:
    """Paths from logs xy (B, A, T, 2), yaw (B, A, T), valid (B, A, T)."""
    t = valid.shape[-1]
    order = torch.argsort((~valid).to(torch.int8), dim=-1, stable=True)
    pts = torch.gather(xy, 2, order[..., None].expand(*order.shape, 2))
    pyaw = torch.gather(yaw, 2, order)
    count = valid.sum(-1)
    k = torch.arange(t, device=xy.device)
    point_valid = k < count[..., None]
    seg = torch.linalg.vector_norm(pts[..., 1:, :] - pts[..., :-1, :], dim=-1) * point_valid[..., 1:]
    arc = torch.cat([torch.zeros_like(seg[..., :1]), torch.cumsum(seg, dim=-1)], dim=-1)
    last = (count - 1).clamp(min=0)
    # Pad beyond the last valid point with the last point (arc stays at the total).
    last_pt = torch.gather(pts, 2, last[..., None, None].expand(*last.shape, 1, 2))  # (B, A, 1, 2)
    pts = torch.where(point_valid[..., None], pts, last_pt)
    pyaw = torch.where(point_valid, pyaw, torch.gather(pyaw, 2, last[..., None]))
    rank = (torch.cumsum(valid.long(), dim=-1) - 1).clamp(min=0)
    time_arc = torch.where(valid, torch.gather(arc, 2, rank), torch.zeros_like(arc[..., :t]))
    return Paths(pts, pyaw, arc, arc[..., -1], count, time_arc)


def path_pose(paths: Paths, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(xy (B, A, 2), yaw (B, A)) at arc length s (B, A), clamped to the path."""
    p = paths.arc.shape[-1]
    s = torch.minimum(s.clamp(min=0.0), paths.length)
    hi = torch.searchsorted(paths.arc.contiguous(), s[..., None].contiguous(), right=True)[..., 0]
    hi = torch.minimum(hi, (paths.count - 1).clamp(min=0)).clamp(min=1 if p > 1 else 0)
    lo = (hi - 1).clamp(min=0)
    a0, a1 = torch.gather(paths.arc, 2, lo[..., None])[..., 0], torch.gather(paths.arc, 2, hi[..., None])[..., 0]
    span = a1 - a0
    u = torch.where(span > 1e-9, (s - a0) / span.clamp(min=1e-9), torch.zeros_like(s)).clamp(0.0, 1.0)
    g2 = lambda i: torch.gather(paths.xy, 2, i[..., None, None].expand(*i.shape, 1, 2))[..., 0, :]  # noqa: E731
    xy = g2(lo) + u[..., None] * (g2(hi) - g2(lo))
    y0, y1 = torch.gather(paths.yaw, 2, lo[..., None])[..., 0], torch.gather(paths.yaw, 2, hi[..., None])[..., 0]
    return xy, wrap_angle(y0 + u * wrap_angle(y1 - y0))


def find_leads(
    xy: torch.Tensor,
    yaw: torch.Tensor,
    vel: torch.Tensor,
    length: torch.Tensor,
    width: torch.Tensor,
    valid: torch.Tensor,
    follower: torch.Tensor,
    lookahead: float,
    exhaustive: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(has_lead, gap [m], v_lead [m/s]), each (B, A), for the objects marked `follower` (B, A).

    xy (B, A, 2), yaw, length, width (B, A), vel (B, A, 2), valid (B, A) at the current step.
    Valid objects are first compacted to the front of the slot axis and the slots beyond the
    largest valid count dropped (padding never leads or follows), then candidate pairs are
    filtered by bounding circles. exhaustive=True skips both (the reference for tests).
    """
    if exhaustive:
        return _find_leads(xy, yaw, vel, length, width, valid, follower, lookahead, exhaustive=True)
    b, a = valid.shape
    keep = max(int(valid.sum(1).max()) if b else 0, 1)
    order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)[:, :keep]  # (B, K) valid first
    g = lambda t: torch.gather(t, 1, order)  # noqa: E731
    g2 = lambda t: torch.gather(t, 1, order[..., None].expand(-1, -1, 2))  # noqa: E731
    has, gap, v_lead = _find_leads(g2(xy), g(yaw), g2(vel), g(length), g(width), g(valid), g(follower), lookahead)
    out = [has.new_zeros((b, a)), gap.new_zeros((b, a)), v_lead.new_zeros((b, a))]
    return tuple(o.scatter(1, order, v) for o, v in zip(out, (has, gap, v_lead), strict=True))  # type: ignore[return-value]


def _find_leads(
    xy: torch.Tensor,
    yaw: torch.Tensor,
    vel: torch.Tensor,
    length: torch.Tensor,
    width: torch.Tensor,
    valid: torch.Tensor,
    follower: torch.Tensor,
    lookahead: float,
    exhaustive: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """find_leads on the given slots; exhaustive=True runs the overlap test on every pair."""
    b, a = valid.shape
    cos, sin = torch.cos(yaw), torch.sin(yaw)
    ahead = 0.5 * (1.0 + lookahead)  # look-ahead box centre, m ahead of the object's centre
    box_len = (lookahead - 1.0) + length
    cx, cy = xy[..., 0] + ahead * cos, xy[..., 1] + ahead * sin
    look = box_corners(cx, cy, yaw, box_len, width)  # (B, A, 4, 2)
    boxes = box_corners(xy[..., 0], xy[..., 1], yaw, length, width)
    pair = follower[:, :, None] & valid[:, None, :] & ~torch.eye(a, dtype=torch.bool, device=xy.device)[None]
    if not exhaustive:  # bounding circles: |c_look - c_j| <= r_look + r_j is necessary for overlap
        r_look = 0.5 * torch.hypot(box_len, width)
        r_obj = 0.5 * torch.hypot(length, width)
        d = torch.linalg.vector_norm(torch.stack([cx, cy], -1)[:, :, None] - xy[:, None, :], dim=-1)
        pair &= d <= (r_look[:, :, None] + r_obj[:, None, :])
    bi, fi, li = torch.nonzero(pair, as_tuple=True)  # candidate (scenario, follower, lead)
    hit = boxes_overlap(look[bi, fi], boxes[bi, li])
    bi, fi, li = bi[hit], fi[hit], li[hit]
    # Gap along the follower's heading, from its front bumper to the lead's nearest extent.
    c, s = cos[bi, fi], sin[bi, fi]
    rel = xy[bi, li] - xy[bi, fi]
    along = rel[:, 0] * c + rel[:, 1] * s
    dpsi = yaw[bi, li] - yaw[bi, fi]
    extent = 0.5 * (torch.cos(dpsi).abs() * length[bi, li] + torch.sin(dpsi).abs() * width[bi, li])
    gap = (along - 0.5 * length[bi, fi] - extent).clamp(min=MIN_GAP)
    v_lead = vel[bi, li, 0] * c + vel[bi, li, 1] * s
    flat = bi * a + fi
    best_gap = torch.full((b * a,), float("inf"), dtype=xy.dtype, device=xy.device)
    best_gap = best_gap.scatter_reduce(0, flat, gap, reduce="amin")
    # v_lead of the closest lead: the pair whose gap equals the follower's minimum.
    closest = gap <= best_gap[flat]
    lead_v = torch.zeros(b * a, dtype=xy.dtype, device=xy.device)
    lead_v = lead_v.scatter_reduce(0, flat[closest], v_lead[closest], reduce="amin", include_self=False)
    has = torch.isfinite(best_gap)
    return has.view(b, a), torch.where(has, best_gap, 0.0).view(b, a), lead_v.view(b, a)


def idm_step(
    s: torch.Tensor, v: torch.Tensor, paths: Paths, has_lead, gap, v_lead, p: IdmParams, dt: float = DT
) -> tuple[torch.Tensor, torch.Tensor]:
    """(s_new, v_new) (B, A) after one step along the paths."""
    acc = idm_acceleration(v, v_lead, gap, has_lead, p)
    v_new = torch.clamp(v + acc * dt, min=0.0)
    s_new = torch.minimum(s + 0.5 * (v + v_new) * dt, paths.length)
    v_new = torch.where(s_new >= paths.length, torch.zeros_like(v_new), v_new)
    return s_new, v_new
