"""Route and progress ratio on the SDC's logged trajectory (SPEC §2, routing "LT"), batched torch.

The route is the SDC's valid logged xy over t = 0..90 as a polyline (invalid steps skipped).
s(q) is the arc length of the projection of q onto the route, searched only among segments
whose arc range lies within [s_prev − behind, s_prev + ahead] of the previous projection, so
that routes that loop or cross themselves never make progress jump. Progress ratio:
    PR = clip((s − s0) / (s_end − s0), 0, 1), and PR = 1 within `done_radius` (3 m) of the route
    end or when the route is shorter than 0.5 m.
This is the progress of the end-at-arrival protocol (the paper's text).

`log_progress` is the progress of the full-episode protocol (the published numbers, computed as
the EasyChauffeur authors' evaluation code does): with L the arc length of the whole valid logged
trajectory and d_rem the logged arc length remaining after the valid logged point nearest to the
SDC (nearest over all of them, no search window),
    progress = (L − d_rem) / L, and 1 when L <= 3 m or d_rem <= 3 m.
It starts above 0 (the log's first second lies behind the SDC at t = 10) and can jump where a
route loops back near itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

DONE_RADIUS = 3.0  # m: within this distance of the route end, progress is complete
MIN_ROUTE_LENGTH = 0.5  # m: shorter routes count as complete
SEARCH_BEHIND = 5.0  # m of arc searched behind the previous projection
SEARCH_AHEAD = 30.0  # m of arc searched ahead (> 6 m/step at 60 m/s, with margin)
LOG_PROGRESS_DONE = 3.0  # m: full-episode protocol, progress 1 when L or d_rem is at most this


@dataclass(frozen=True)
class Route:
    """Route polylines of B scenarios, P = T points each (valid points first)."""

    points: torch.Tensor  # (B, P, 2) valid logged xy, compacted to the front [m]
    seg_valid: torch.Tensor  # (B, P-1) bool: segment k joins points k and k+1
    seg_start: torch.Tensor  # (B, P-1) arc length at the start of segment k [m]
    seg_length: torch.Tensor  # (B, P-1) [m]
    time_arc: torch.Tensor  # (B, T) arc length of the logged point at each step (0 where invalid)
    length: torch.Tensor  # (B,) total route length [m]
    end: torch.Tensor  # (B, 2) last valid point [m]
    point_arc: torch.Tensor  # (B, P) arc length at each point [m]
    point_valid: torch.Tensor  # (B, P) bool: point k is a valid logged point


def build_route(xy: torch.Tensor, valid: torch.Tensor) -> Route:
    """Route from the SDC log: xy (B, T, 2), valid (B, T) bool."""
    b, t = valid.shape
    order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)  # valid steps first, in time order
    points = torch.gather(xy, 1, order[..., None].expand(b, t, 2))
    count = valid.sum(dim=1)  # (B,)
    k = torch.arange(t - 1, device=xy.device)
    seg_valid = k[None, :] < (count[:, None] - 1)
    seg = torch.linalg.vector_norm(points[:, 1:] - points[:, :-1], dim=-1) * seg_valid
    cum = torch.cat([torch.zeros(b, 1, dtype=xy.dtype, device=xy.device), torch.cumsum(seg, dim=1)], dim=1)  # (B, P)
    # Arc length of each time step: the rank of the step among valid steps indexes `cum`.
    rank = torch.cumsum(valid.long(), dim=1) - 1
    time_arc = torch.where(valid, torch.gather(cum, 1, rank.clamp(min=0)), torch.zeros_like(xy[..., 0]))
    last = (count - 1).clamp(min=0)
    end = torch.gather(points, 1, last[:, None, None].expand(b, 1, 2))[:, 0]
    point_valid = torch.arange(t, device=xy.device)[None, :] < count[:, None]
    return Route(points, seg_valid, cum[:, :-1], seg, time_arc, cum[:, -1], end, cum, point_valid)


def project(route: Route, q: torch.Tensor, s_prev: torch.Tensor) -> torch.Tensor:
    """Arc length (B,) of the projection of q (B, 2) near s_prev (B,) [m]."""
    a, ab = route.points[:, :-1], route.points[:, 1:] - route.points[:, :-1]  # (B, S, 2)
    denom = (ab * ab).sum(-1)
    u = ((q[:, None, :] - a) * ab).sum(-1) / denom.clamp(min=1e-12)
    u = torch.where(denom > 0, u.clamp(0.0, 1.0), torch.zeros_like(u))
    dist = torch.linalg.vector_norm(a + u[..., None] * ab - q[:, None, :], dim=-1)  # (B, S)
    start, end = route.seg_start, route.seg_start + route.seg_length
    window = route.seg_valid & (end >= s_prev[:, None] - SEARCH_BEHIND) & (start <= s_prev[:, None] + SEARCH_AHEAD)
    none = ~window.any(dim=1, keepdim=True)  # fall back to the whole route (e.g. after a big shift)
    usable = torch.where(none, route.seg_valid, window)
    best = dist.masked_fill(~usable, float("inf")).argmin(dim=1, keepdim=True)
    s = torch.gather(start + u * route.seg_length, 1, best)[:, 0]
    return torch.where(route.seg_valid.any(dim=1), s, torch.zeros_like(s))


def progress_ratio(route: Route, q: torch.Tensor, s: torch.Tensor, s0: torch.Tensor) -> torch.Tensor:
    """PR (B,) in [0, 1] for the position q (B, 2) whose arc length is s, starting from s0."""
    remaining = (route.length - s0).clamp(min=1e-9)
    pr = ((s - s0) / remaining).clamp(0.0, 1.0)
    near_end = torch.linalg.vector_norm(q - route.end, dim=-1) <= DONE_RADIUS
    short = route.length < MIN_ROUTE_LENGTH
    return torch.where(near_end | short, torch.ones_like(pr), pr)


def log_progress(route: Route, q: torch.Tensor) -> torch.Tensor:
    """Full-episode protocol progress (B,) in [0, 1] of the SDC at q (B, 2) (module docstring)."""
    dist = torch.linalg.vector_norm(route.points - q[:, None, :], dim=-1)  # (B, P)
    nearest = dist.masked_fill(~route.point_valid, float("inf")).argmin(dim=1, keepdim=True)
    remaining = route.length - torch.gather(route.point_arc, 1, nearest)[:, 0]  # d_rem (B,)
    ratio = (route.length - remaining) / route.length.clamp(min=1e-9)
    done = (route.length <= LOG_PROGRESS_DONE) | (remaining <= LOG_PROGRESS_DONE)
    return torch.where(done, torch.ones_like(ratio), ratio)
