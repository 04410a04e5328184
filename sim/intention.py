"""The intention class of the SDC's logged path (issue 16), batched torch.

The published per-intention tables (the EasyChauffeur authors' evaluation code) label every
scenario by the shape of the SDC's whole logged path (t = 0..90, valid steps only):

- length < 3 m: stationary;
- otherwise resample the path at int(length) points evenly spaced in arc length (about 1 m
  apart), take at each interior point the curvature κ_i = angle(t_i, t_{i+1}) / |segment i|
  between consecutive unit tangents, its maximum κ (rounded to 0.01) with the turn sign at that
  point (sign of cross(t_i, t_{i+1}), + = left), and the heading change |yaw_first − yaw_last|
  (rounded to 0.01; not wrapped, as in that code);
- turning when 0.03 < κ < 0.18 and the heading change > 0.2 rad, or 0.1 < κ < 0.18;
  U-turn when κ ≥ 0.18; otherwise straight. A right U-turn counts as a right turn (the classes
  are stationary, straight, turning_left, turning_right, u_turn_left); a U-turn whose tangents
  exactly reverse (sign 0) counts as left.

Differences from that code, by design: invalid log steps are skipped (it keeps Waymax's fill
value in the path), and yaw_first/last are the first and last valid steps.
"""

from __future__ import annotations

from enum import IntEnum

import torch

from sim.route_progress import build_route

STATIONARY_LENGTH = 3.0  # m
STRAIGHT_CURVATURE = 0.03  # 1/m: above it (with a heading change) a path may be turning
TURN_CURVATURE = 0.10  # 1/m: above it a path is turning whatever its heading change
U_TURN_CURVATURE = 0.18  # 1/m: at or above it, a U-turn
HEADING_CHANGE = 0.2  # rad


class Intention(IntEnum):
    STATIONARY = 0
    STRAIGHT = 1
    TURNING_LEFT = 2
    TURNING_RIGHT = 3
    U_TURN_LEFT = 4

    @property
    def label(self) -> str:
        return self.name.lower()


INTENTIONS = tuple(i.label for i in Intention)  # in table order


def _round2(v: torch.Tensor) -> torch.Tensor:
    return torch.round(v * 100.0) / 100.0


def path_curvature(xy: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(length (B,), max curvature κ (B,) [1/m], its turn sign (B,) in {-1, 0, 1}) of the valid
    points of xy (B, T, 2), resampled at int(length) points; κ = -1 for paths shorter than 3 m."""
    xy = xy.to(torch.float64)
    route = build_route(xy, valid)
    b, p = route.point_arc.shape
    length = route.length
    count = valid.sum(1)  # (B,) valid points
    m = length.floor().long().clamp(min=2)  # resampled points per path
    width = max(int(m.max()) if b else 0, 3)  # at least one interior point (short paths are masked)
    k = torch.arange(width, device=xy.device)
    target = k[None, :].to(xy.dtype) / (m[:, None] - 1).to(xy.dtype) * length[:, None]  # (B, M) arc of each sample
    target = torch.minimum(target, length[:, None])
    arc = torch.where(route.point_valid, route.point_arc, length[:, None])  # nondecreasing per row
    j = torch.searchsorted(arc, target, right=True) - 1
    j = torch.minimum(j.clamp(min=0), (count - 2).clamp(min=0)[:, None])  # segment j joins points j, j + 1
    a = torch.gather(route.points, 1, j[..., None].expand(-1, -1, 2))
    nxt = torch.gather(route.points, 1, (j + 1).clamp(max=p - 1)[..., None].expand(-1, -1, 2))
    a_arc, b_arc = torch.gather(arc, 1, j), torch.gather(arc, 1, (j + 1).clamp(max=p - 1))
    span = b_arc - a_arc
    u = torch.where(span > 0, (target - a_arc) / span.clamp(min=1e-12), torch.zeros_like(span)).clamp(0.0, 1.0)
    pts = a + u[..., None] * (nxt - a)  # (B, M, 2) resampled path
    seg = pts[:, 1:] - pts[:, :-1]  # (B, M-1, 2)
    seg_len = torch.linalg.vector_norm(seg, dim=-1)
    tangent = seg / seg_len.clamp(min=1e-12)[..., None]
    t0, t1 = tangent[:, :-1], tangent[:, 1:]  # (B, M-2, 2)
    angle = torch.arccos((t0 * t1).sum(-1).clamp(-1.0, 1.0))
    curvature = angle / seg_len[:, :-1].clamp(min=1e-12)
    interior = (k[None, : width - 2] + 2) < m[:, None]  # sample i + 2 exists
    curvature = curvature.masked_fill(~interior, float("-inf"))
    best = curvature.argmax(dim=1, keepdim=True)  # the first maximum
    kappa = torch.gather(curvature, 1, best)[:, 0]
    cross = t0[..., 0] * t1[..., 1] - t0[..., 1] * t1[..., 0]
    sign = torch.sign(torch.gather(cross, 1, best)[:, 0])
    short = length < STATIONARY_LENGTH
    return length, torch.where(short, torch.full_like(kappa, -1.0), kappa), torch.where(short, 0.0, sign)


def classify(xy: torch.Tensor, yaw: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Intention codes (B,) int64 (`Intention`) of paths xy (B, T, 2) with yaw (B, T), valid (B, T)."""
    length, kappa, sign = path_curvature(xy, valid)
    kappa = _round2(kappa)
    t = torch.arange(valid.shape[1], device=valid.device)
    first = torch.where(valid, t, valid.shape[1]).argmin(1)
    last = torch.where(valid, t, -1).argmax(1)
    yaw = yaw.to(torch.float64)
    heading = _round2((yaw.gather(1, first[:, None]) - yaw.gather(1, last[:, None])).abs()[:, 0])
    turning = ((kappa > STRAIGHT_CURVATURE) & (kappa < U_TURN_CURVATURE) & (heading > HEADING_CHANGE)) | (
        (kappa > TURN_CURVATURE) & (kappa < U_TURN_CURVATURE)
    )
    u_turn = kappa >= U_TURN_CURVATURE
    right = sign < 0
    const = lambda c: torch.full_like(length, int(c), dtype=torch.long)  # noqa: E731
    code = const(Intention.STRAIGHT)
    code = torch.where(turning & ~right, const(Intention.TURNING_LEFT), code)
    code = torch.where((turning | u_turn) & right, const(Intention.TURNING_RIGHT), code)  # right U-turns too
    code = torch.where(u_turn & ~right, const(Intention.U_TURN_LEFT), code)
    return torch.where(length < STATIONARY_LENGTH, const(Intention.STATIONARY), code)


def sdc_intention(scenario) -> torch.Tensor:
    """(B,) intention codes of a batch's SDCs (scenario: sim.scenario.Scenario)."""
    log, b = scenario.log, scenario.batch_size
    rows = torch.arange(b, device=log.valid.device)
    sdc = scenario.objects.sdc_index
    return classify(log.xyz[rows, sdc, :, :2], log.yaw[rows, sdc], log.valid[rows, sdc])
