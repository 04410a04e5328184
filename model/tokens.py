"""Observation tokens (SPEC §3): one rectangle per token, in the SDC's frame, batched.

Every token is 7 numbers `[type, x, y, w, h, yaw, attr]` in the SDC frame at the current step
(x forward, y left; metres, radians). The layout is fixed and declared once (`TokenLayout`):

    [ego (bicycle only)] [route x max_route] [road x max_road] [agent x max_agents]

- route: the SDC's logged route rectangles (RDP at ingest, `Scenario.route`), width = SDC width,
  h = segment length, attr = segment index; the segment nearest to the SDC (by centre) and the
  ones after it, keeping `route_behind` before it, in route order, at most max_route (20).
- road: road-edge rectangles (types 15/16, width 0.5 m) whose centre lies in the field of view
  |x| <= fov_x (40 m), |y| <= fov_y (10 m), the max_road (40) nearest first, attr = segment index.
- agent: other valid objects with their centre in the field of view, nearest first (at most
  max_agents = 128): [x, y, width, length, yaw, speed].
- ego: [0, 0, width, length, 0, speed]. The SPEC gives the ego token to the bicycle model only;
  ecd gives it to both by default (`ego_token`), because without it a waypoint planner cannot
  observe its own speed, and its action is a displacement per step: on the synthetic data
  IL-waypoints without the ego token reached AR 28.75 % after 5 epochs (constant velocity:
  55 %), with a Δx error of 0.15 m per step. `TokenLayout.for_dynamics(d, ego_token=False)`
  (`--no-ego-token`) reproduces the SPEC.

Layouts by name (`LAYOUTS`, `--layout`): `paper`, the SPEC's above, and `path` (issue 39), where
the route slots hold the SDC's logged path itself, sampled at fixed arc lengths `path_offsets`
(m, from the SDC's projection on it: 2 m behind to 60 m ahead, 1 m apart near the SDC): each
[x, y, w = SDC width, h = the gap to the next sample, yaw = the path's heading, attr = the path
left to the route's end from the sample, m, negative past it]. The first samples read the SDC's
lateral and heading error exactly (the RDP rectangles are up to 0.5 m off the path), and past the
route's end the samples continue straight along its last heading, so the planner still sees
where the end is once it has driven past. The slots' count and the token's width stay those of
`paper`, so every encoder takes either.

`clock` (layout `path-clock`, issue 40) puts the episode's clock in the ego token's x and y,
which are zero otherwise: x = the time left to the episode's last step [s], y = the pace that
reaches the route's end in that time, (route length - the SDC's arc on it) / time left [m/s],
clipped to [0, CLOCK_PACE_CLIP]. Without it the log's pace is unobservable: a planner sees how
far the end is but not how long it has to get there (docs/results.md, issue 40).

Empty slots are zeros with mask False; the mask, never the values, says what is padding.
`tokenise` is the one batched function behind both `ecd tokenise` (offline shards) and online
observations in the simulator (`observe`); ties in distance keep slot order (stable sorts).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from enum import StrEnum

import torch

from model.presets import LayoutName
from sim.dynamics import wrap_angle
from sim.idm import path_poses
from sim.scenario import DT, RectSegments, _TensorTree
from sim.tree import tree_map

TOKEN_TYPES = {"route": 0, "road": 1, "agent": 2, "ego": 3}
TOKEN_WIDTH = 7  # type, x, y, w, h, yaw, attr
LAYOUT_VERSION = 1
PATH_OFFSETS = (-2.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 14.0, 17.0, 20.0, 24.0, 28.0, 33.0, 40.0,
                50.0, 60.0)  # fmt: skip  # m of arc from the SDC's projection on its logged path
PATH_REMAINING_CLIP = 100.0  # m: the path-left attribute is clipped to ±this
CLOCK_PACE_CLIP = 30.0  # m/s: the clock's pace attribute is clipped to [0, this]


class RouteMode(StrEnum):
    """What the route slots hold (module docstring)."""

    RDP = "rdp"  # the store's RDP rectangles of the logged route (the SPEC)
    PATH = "path"  # the logged path sampled at fixed arc lengths from the SDC


LAYOUTS = {  # --layout NAME: TokenLayout fields
    LayoutName.PAPER: {},
    LayoutName.PATH: {"route": RouteMode.PATH},
    LayoutName.PATH_CLOCK: {"route": RouteMode.PATH, "clock": True},
}


@dataclass(frozen=True)
class TokenLayout:
    ego: bool = True  # the ego token (SPEC: bicycle only; ecd: both by default, see above)
    max_route: int = 20
    max_road: int = 40
    max_agents: int = 128
    fov_x: float = 40.0  # m, half-length of the field of view along x
    fov_y: float = 10.0  # m, half-width along y
    route_behind: int = 1  # route segments kept before the nearest one
    version: int = LAYOUT_VERSION
    route: RouteMode = RouteMode.RDP
    path_offsets: tuple[float, ...] = field(default=PATH_OFFSETS)  # route = path: the samples' arc offsets [m]
    clock: bool = False  # the time left and the pace it needs in the ego token (module docstring)

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "route", RouteMode(self.route))
        except ValueError:
            raise ValueError(f"unknown route mode {self.route!r}; expected one of {', '.join(RouteMode)}") from None
        offsets = tuple(float(v) for v in self.path_offsets)
        if self.route is RouteMode.PATH and (len(offsets) < 2 or list(offsets) != sorted(set(offsets))):
            raise ValueError(f"path_offsets must be at least two increasing numbers, got {offsets}")
        object.__setattr__(self, "path_offsets", offsets)
        if self.clock and not self.ego:
            raise ValueError("the clock rides on the ego token: a clock layout needs ego=True")

    @classmethod
    def for_dynamics(cls, dynamics: str, ego_token: bool = True, layout: str = LayoutName.PAPER, **kw) -> TokenLayout:
        """The layout `layout` (LAYOUTS) of a model acting with `dynamics`; ego_token=False drops
        the ego token from the waypoint (delta) model as the SPEC does."""
        if layout not in LAYOUTS:
            raise ValueError(f"unknown layout {layout!r}; expected one of {', '.join(LAYOUTS)}")
        return cls(ego=dynamics == "bicycle" or ego_token, **{**LAYOUTS[LayoutName(layout)], **kw})

    @property
    def name(self) -> LayoutName:
        """The LAYOUTS name of this layout's route mode and clock."""
        return LayoutName.of_record(self.to_dict())

    @property
    def counts(self) -> dict[str, int]:
        route = self.max_route if self.route is RouteMode.RDP else len(self.path_offsets)
        return {"ego": int(self.ego), "route": route, "road": self.max_road, "agent": self.max_agents}

    @property
    def num_tokens(self) -> int:
        return sum(self.counts.values())

    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, n in self.counts.items():
            out[name] = slice(start, start + n)
            start += n
        return out

    def to_dict(self) -> dict:
        """The fields, without the path ones under the paper's RDP route and without `clock` when
        off: the records made before they existed stay the same (and so do their fingerprints)."""
        out = asdict(self)
        if not self.clock:
            del out["clock"]
        if self.route is RouteMode.RDP:
            del out["route"], out["path_offsets"]
        else:
            out["route"], out["path_offsets"] = str(self.route), list(self.path_offsets)
        return out


@dataclass(frozen=True)
class Tokens(_TensorTree):
    values: torch.Tensor  # (B, N, 7) float32
    mask: torch.Tensor  # (B, N) bool, True = a real token


def _to_frame(x, y, ex, ey, eyaw):
    """(x', y') of world positions (B, K) in the frames of (ex, ey, eyaw) (B,)."""
    c, s = torch.cos(eyaw)[:, None], torch.sin(eyaw)[:, None]
    dx, dy = x - ex[:, None], y - ey[:, None]
    return c * dx + s * dy, -s * dx + c * dy


def _yaw_in_frame(yaw, eyaw):
    """Headings (B, K) relative to eyaw (B,), wrapped: taken after the gather, for the kept tokens only."""
    return wrap_angle(yaw - eyaw[:, None])


_SLOT_BITS = 24  # slots per row the exact top-k key leaves room for (16.7 M)


def _nearest(dist: torch.Tensor, keep: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(index (B, k), valid (B, k)): up to k kept entries by increasing distance, ties by slot.

    The order of a stable sort. When k is well below the row length, a top-k on one int64 key
    per entry gives it for less: a float32 distance ≥ 0 (or inf, or NaN) read as int32 bits keeps
    its order, shifted up with the slot index below it, so every key is unique and the k smallest
    keys are the stable sort's first k."""
    dist = dist.masked_fill(~keep, float("inf"))
    n = dist.shape[1]
    if dist.dtype != torch.float32 or 2 * k > n or n >= 1 << _SLOT_BITS:
        return _fit(torch.sort(dist, dim=1, stable=True).indices, keep, k)
    slot = torch.arange(n, device=dist.device)
    key = (dist.view(torch.int32).to(torch.int64) << _SLOT_BITS) | slot  # hypot ≥ +0: the bits are non-negative
    order = torch.topk(key, k, dim=1, largest=False, sorted=True).values & ((1 << _SLOT_BITS) - 1)
    return order, torch.gather(keep, 1, order)


@dataclass(frozen=True)
class PathSamples(_TensorTree):
    """The SDC's logged path at K arc lengths (TokenLayout.path_offsets from its projection)."""

    pose: torch.Tensor  # (B, K, 3) world x, y [m], heading [rad]
    remaining: torch.Tensor  # (B, K) path left to the route's end from each sample [m], < 0 past it
    valid: torch.Tensor  # (B, K) bool: the path has at least two logged points


def path_samples(paths, s: torch.Tensor, offsets: tuple[float, ...]) -> PathSamples:
    """Samples of one-object paths (sim.idm.Paths (B, 1, P)) at arc lengths s (B,) + offsets (K,),
    interpolated between logged points, continued straight along the last heading past the end."""
    q = s[:, None] + torch.tensor(offsets, dtype=s.dtype, device=s.device)  # (B, K)
    xy, heading = path_poses(paths, q[:, None])  # (B, 1, K, 2), (B, 1, K)
    remaining = (paths.length[:, :1] - q).clamp(-PATH_REMAINING_CLIP, PATH_REMAINING_CLIP)
    valid = (paths.count[:, :1] >= 2).expand_as(q)
    return PathSamples(torch.cat([xy[:, 0], heading[:, 0, :, None]], -1), remaining, valid)


def _pack(kind: str, parts: list[torch.Tensor], valid: torch.Tensor) -> torch.Tensor:
    """(B, K, 7) tokens of one type from six (B, K) attributes; zeros where not valid."""
    t = torch.full_like(parts[0], float(TOKEN_TYPES[kind]))
    tok = torch.stack([t, *parts], dim=-1)
    return torch.where(valid[..., None], tok, torch.zeros_like(tok))


def tokenise(
    layout: TokenLayout,
    ego_pose: torch.Tensor,
    ego_size: torch.Tensor,
    ego_speed: torch.Tensor,
    route: RectSegments,
    road_edges: RectSegments,
    obj_pose: torch.Tensor,
    obj_size: torch.Tensor,
    obj_speed: torch.Tensor,
    obj_valid: torch.Tensor,
    path: PathSamples | None = None,
    clock: torch.Tensor | None = None,
) -> Tokens:
    """Tokens of B scenes.

    ego_pose (B, 3) world x, y, yaw; ego_size (B, 2) length, width; ego_speed (B,);
    route, road_edges: world-frame rectangles (B, S|E, 5) (x, y, width, length, yaw);
    obj_pose (B, A, 3), obj_size (B, A, 2) length, width, obj_speed (B, A), obj_valid (B, A)
    (the SDC itself must be marked invalid here); path: the logged path's samples, which the
    route slots hold under RouteMode.PATH (`path_samples`; route is then unused); clock (B, 2)
    the time left [s] and the pace it needs [m/s] (`clock_features`), which a clock layout needs.
    """
    ex, ey, eyaw = ego_pose.unbind(-1)
    parts: list[tuple[torch.Tensor, torch.Tensor]] = []  # (tokens (B, K, 7), valid (B, K)) per type
    if layout.ego:
        b = ego_pose.shape[0]
        zero = torch.zeros(b, 1, dtype=ego_pose.dtype, device=ego_pose.device)
        x, y = zero, zero
        if layout.clock:
            if clock is None:
                raise ValueError("a clock layout needs the clock's features (clock_features)")
            x, y = clock.to(ego_pose.dtype).unbind(-1)
            x, y = x[:, None], y[:, None]
        ego = [x, y, ego_size[:, 1:2], ego_size[:, 0:1], zero, ego_speed[:, None]]
        on = torch.ones(b, 1, dtype=torch.bool, device=ego_pose.device)
        parts.append((_pack("ego", ego, on), on))

    if layout.route is RouteMode.PATH:
        if path is None:
            raise ValueError("a path layout needs the path's samples (path_samples)")
        parts.append(_path_tokens(layout, path, ego_pose, ego_size))
    else:
        parts.append(_route_tokens(layout, route, ex, ey, eyaw))

    # Road edges: centre in the field of view, nearest first.
    e = road_edges.rect
    qx, qy = _to_frame(e[..., 0], e[..., 1], ex, ey, eyaw)
    inside = road_edges.valid & (qx.abs() <= layout.fov_x) & (qy.abs() <= layout.fov_y)
    order, ok = _nearest(torch.hypot(qx, qy), inside, layout.max_road)
    g = lambda t: torch.gather(t, 1, order)  # noqa: E731
    road = [g(qx), g(qy), g(e[..., 2]), g(e[..., 3]), _yaw_in_frame(g(e[..., 4]), eyaw)]
    road.append(g(road_edges.index).to(qx.dtype))
    parts.append((_pack("road", road, ok), ok))

    # Agents: centre in the field of view, nearest first.
    ax, ay = _to_frame(obj_pose[..., 0], obj_pose[..., 1], ex, ey, eyaw)
    inside = obj_valid & (ax.abs() <= layout.fov_x) & (ay.abs() <= layout.fov_y)
    order, ok = _nearest(torch.hypot(ax, ay), inside, layout.max_agents)
    g = lambda t: torch.gather(t, 1, order)  # noqa: E731
    agent = [g(ax), g(ay), g(obj_size[..., 1]), g(obj_size[..., 0]), _yaw_in_frame(g(obj_pose[..., 2]), eyaw),
             g(obj_speed)]  # fmt: skip
    parts.append((_pack("agent", agent, ok), ok))

    values = torch.cat([p for p, _ in parts], dim=1).to(torch.float32)
    mask = torch.cat([m for _, m in parts], dim=1)
    return Tokens(values, mask)


def _route_tokens(layout: TokenLayout, route: RectSegments, ex, ey, eyaw) -> tuple[torch.Tensor, torch.Tensor]:
    """(tokens (B, max_route, 7), valid): the RDP route rectangles from the one nearest the SDC on, in route order."""
    r = route.rect
    rx, ry = _to_frame(r[..., 0], r[..., 1], ex, ey, eyaw)
    dist = torch.hypot(rx, ry).masked_fill(~route.valid, float("inf"))
    nearest = torch.gather(route.index, 1, dist.argmin(dim=1, keepdim=True))  # (B, 1)
    keep = route.valid & (route.index >= nearest - layout.route_behind)
    rank = torch.cumsum(keep.long(), dim=1) - 1
    keep &= rank < layout.max_route
    # Order kept segments by rank: a stable sort of (not kept, rank) puts them first in order.
    order = torch.sort(torch.where(keep, rank, rank.new_full((), 1 << 30)), dim=1, stable=True).indices
    order, ok = _fit(order, keep, layout.max_route)
    g = lambda t: torch.gather(t, 1, order)  # noqa: E731
    route_parts = [g(rx), g(ry), g(r[..., 2]), g(r[..., 3]), _yaw_in_frame(g(r[..., 4]), eyaw)]
    return _pack("route", [*route_parts, g(route.index).to(rx.dtype)], ok), ok


def _path_tokens(layout: TokenLayout, path: PathSamples, ego_pose, ego_size) -> tuple[torch.Tensor, torch.Tensor]:
    """(tokens (B, K, 7), valid): the path samples in the SDC frame (module docstring)."""
    ex, ey, eyaw = ego_pose.unbind(-1)
    px, py = _to_frame(path.pose[..., 0], path.pose[..., 1], ex, ey, eyaw)
    offsets = torch.tensor(layout.path_offsets, dtype=px.dtype, device=px.device)
    gap = torch.diff(offsets, append=offsets[-1:] + (offsets[-1] - offsets[-2]))  # (K,) to the next sample [m]
    width = ego_size[:, 1:2].expand_as(px)
    parts = [px, py, width, gap.expand_as(px), _yaw_in_frame(path.pose[..., 2], eyaw), path.remaining.to(px.dtype)]
    return _pack("route", parts, path.valid), path.valid


def _fit(order: torch.Tensor, keep: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """First k entries of `order` (B, n) and whether each is kept, padded to k."""
    n = order.shape[1]
    order = order[:, : min(k, n)]
    ok = torch.gather(keep, 1, order)
    if n < k:
        order = torch.cat([order, order.new_zeros(order.shape[0], k - n)], dim=1)
        ok = torch.cat([ok, ok.new_zeros(ok.shape[0], k - n)], dim=1)
    return order, ok


def clock_features(t: torch.Tensor, last_step: int, route_left: torch.Tensor) -> torch.Tensor:
    """(B, 2) the clock attributes of the ego token: the time left from step t (B,) to `last_step`
    [s] and the pace that covers route_left (B,) [m] in it, clipped to [0, CLOCK_PACE_CLIP] [m/s]."""
    time_left = (last_step - t).to(route_left.dtype) * DT
    pace = route_left.clamp(min=0.0) / time_left.clamp(min=DT)
    return torch.stack([time_left, pace.clamp(max=CLOCK_PACE_CLIP)], dim=-1)


def observe(sim, state, layout: TokenLayout, rows: torch.Tensor | None = None) -> Tokens:
    """Online observation of the simulator state (sim.env.Simulator, sim.env.SimState); with
    `rows` (M,) only those scenarios' (M, ...) tokens: the same rows `observe(...)` gives, at the
    cost of M scenarios (each row is tokenised on its own)."""
    b, s = sim.bidx, sim.sdc
    xyz, yaw, vel, valid = state.xyz, state.yaw, state.vel, state.valid & ~sim.sdc_onehot
    length, width, sc = sim.length, sim.width, sim.scenario
    route, edges = sc.route, sc.road_edges
    route_s, t = state.route_s, state.t
    if rows is not None:
        pick = lambda t: t.index_select(0, rows)  # noqa: E731
        b, s = torch.arange(rows.numel(), device=rows.device), pick(s)
        xyz, yaw, vel, valid, length, width = map(pick, (xyz, yaw, vel, valid, length, width))
        route, edges = tree_map(pick, route), tree_map(pick, edges)
        route_s, t = pick(route_s), pick(t)
    ego_pose = torch.stack([xyz[b, s, 0], xyz[b, s, 1], yaw[b, s]], dim=-1)
    ego_size = torch.stack([length[b, s], width[b, s]], dim=-1)
    speed = torch.linalg.vector_norm(vel, dim=-1)  # (B, A)
    obj_pose = torch.cat([xyz[..., :2], yaw[..., None]], dim=-1)
    obj_size = torch.stack([length, width], dim=-1)
    path = None
    if layout.route is RouteMode.PATH:
        paths = sim.sdc_paths if rows is None else tree_map(pick, sim.sdc_paths)
        path = path_samples(paths, route_s, layout.path_offsets)
    clock = None
    if layout.clock:
        route_length = sim.route.length if rows is None else pick(sim.route.length)
        clock = clock_features(t, sim.config.last_step, route_length - route_s)
    return tokenise(layout, ego_pose, ego_size, speed[b, s], route, edges, obj_pose, obj_size, speed, valid, path,
                    clock)  # fmt: skip


def layout_matches(a: dict, b: dict) -> bool:
    """Whether two layout dicts describe the same tokens (float fields compared exactly)."""
    return all(
        a.get(k) == b.get(k) or (isinstance(a.get(k), float) and math.isclose(a[k], b[k])) for k in set(a) | set(b)
    )
