"""IDM route-following agents (SPEC §2, reactive setting), batched over scenarios and objects.

Two sets of conventions share the IDM law; every convention is a field of `IdmParams`, and
`IdmParams.waymax()` (the default) / `IdmParams.ecd()` select them as a whole:

- control_set, who IDM drives. waymax: non-SDC objects with no overlap at log t = 0 in a test
  *without* a validity mask (invalid boxes sit at (−1, −1) and overlap each other, so objects
  invalid at t = 0 stay on the log); valid: non-SDC objects valid at the first step with no
  overlap among valid objects at t = 0.
- gap_model. boxes (waymax): 11 follower-sized boxes at 0..10 m ahead, gap = k m of the first box
  that overlaps another valid object (k = 0: 0.1 m); bumper (ecd): one look-ahead box over
  1..10 m, gap from the front bumper to the lead's nearest extent.
- lead_speed. scalar (waymax): the lead's speed; projected (ecd): its velocity along the
  follower's heading.
- path_following. tangent (waymax): move (v + v')/2·dt along the own yaw, project onto the
  tangent at the nearest logged point and take its yaw, the speed held at the log's last point or
  more than 5 m off it; arc (ecd): arc length along the logged path, the pose interpolated.
- path_end, past the log's last point. waymax: continue along the last yaw. ecd: leave (the
  default: the object drops out, as in the log), brake (at ≤ b to a stop), continue, or stop
  (0 m/s at once: ecd before issue 11, a phantom obstacle).

The ecd reading, in detail: each controlled object moves along its own logged path (its valid
logged xy over t = 0..90 as a polyline), keeping an arc-length coordinate s and a speed v:
    s* = s0 + max(0, v·T + v·(v − v_lead) / (2·√(a·b)))      (s* = 0 without a lead)
    acc = a·(1 − (v/v0)^δ − (s*/gap)²),  v_new = max(0, v + acc·dt),  s_new = s + (v + v_new)/2·dt
Position is interpolated on the path at s_new, heading from the log (the logged yaw of the path
points, interpolated). What happens at the path's end is `path_end`.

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
from dataclasses import dataclass, fields, replace
from enum import StrEnum

import torch

from sim.choices import IdmMode
from sim.dynamics import wrap_angle
from sim.overlap import box_corners, boxes_overlap, overlapping_objects
from sim.scenario import DT, _TensorTree

MIN_GAP = 0.1  # m, keeps (s*/gap)² finite
OFF_LOG_HOLD = 5.0  # m: waymax path following keeps the velocity this far off the log
END_OF_LOG = 0.05  # m: ... and within this distance of the log's last point


class ControlSet(StrEnum):
    WAYMAX = "waymax"
    VALID = "valid"


class GapModel(StrEnum):
    BOXES = "boxes"
    BUMPER = "bumper"


class LeadSpeed(StrEnum):
    SCALAR = "scalar"
    PROJECTED = "projected"


class PathFollowing(StrEnum):
    TANGENT = "tangent"
    ARC = "arc"


class PathEnd(StrEnum):
    CONTINUE = "continue"
    LEAVE = "leave"
    BRAKE = "brake"
    STOP = "stop"


@dataclass(frozen=True)
class IdmParams:
    """SPEC §2 law and defaults; lookahead is Waymax's 10 m (known to miss stopped leads).
    The conventions default to Waymax's (module docstring)."""

    min_spacing: float = 2.0  # s0 [m]
    time_headway: float = 2.0  # T [s]
    max_accel: float = 2.0  # a [m/s²]
    comfort_decel: float = 4.0  # b [m/s²]
    exponent: float = 4.0  # δ
    desired_speed: float = 30.0  # v0 [m/s]
    lookahead: float = 10.0  # L [m]
    control_set: ControlSet = ControlSet.WAYMAX
    gap_model: GapModel = GapModel.BOXES
    lead_speed: LeadSpeed = LeadSpeed.SCALAR
    path_following: PathFollowing = PathFollowing.TANGENT
    path_end: PathEnd = PathEnd.CONTINUE

    def __post_init__(self) -> None:
        for name, kind in (("control_set", ControlSet), ("gap_model", GapModel), ("lead_speed", LeadSpeed),
                           ("path_following", PathFollowing), ("path_end", PathEnd)):  # fmt: skip
            object.__setattr__(self, name, kind(getattr(self, name)))
        if self.path_following is PathFollowing.TANGENT and self.path_end is not PathEnd.CONTINUE:
            raise ValueError("tangent path following continues past the log (path_end=continue)")

    @classmethod
    def waymax(cls, **kw) -> IdmParams:
        return cls(**kw)

    @classmethod
    def ecd(cls, **kw) -> IdmParams:
        base = cls(control_set=ControlSet.VALID, gap_model=GapModel.BUMPER, lead_speed=LeadSpeed.PROJECTED,
                   path_following=PathFollowing.ARC, path_end=PathEnd.LEAVE)  # fmt: skip
        return replace(base, **kw)

    @classmethod
    def for_mode(cls, mode: IdmMode | str) -> IdmParams:
        """The convention set `--idm` names: Waymax's IDMRoutePolicy or ecd's own reading."""
        return cls.waymax() if IdmMode(mode) is IdmMode.WAYMAX else cls.ecd()


def legacy_params() -> IdmParams:
    """The IDM of ecd before issue 11 (for evaluation outputs that do not record theirs)."""
    return IdmParams.ecd(path_end=PathEnd.STOP)


def control_set(log_xy0, log_yaw0, length, width, valid0, valid_first, sdc_onehot, mode: ControlSet):
    """(B, A) bool: the objects IDM drives. log_* (B, A, ...) at t = 0; valid_first: at the first step.

    waymax: no overlap at t = 0 in a test over every slot with no validity mask, the invalid ones
    at Waymax's fill box (centre (−1, −1), 1 m x 1 m, yaw −1): two or more invalid slots overlap
    each other, so objects invalid at t = 0 stay on the log. valid: valid at the first step and
    no overlap with another valid object at t = 0.
    """
    if mode is ControlSet.WAYMAX:
        fill = torch.full_like(log_yaw0, -1.0)
        xy = torch.where(valid0[..., None], log_xy0, fill[..., None].expand_as(log_xy0))
        yaw = torch.where(valid0, log_yaw0, fill)
        ln, wd = torch.where(valid0, length, -fill), torch.where(valid0, width, -fill)
        at_zero = overlapping_objects(xy, yaw, ln, wd, torch.ones_like(valid0))
        return ~sdc_onehot & ~at_zero
    at_zero = overlapping_objects(log_xy0, log_yaw0, length, width, valid0)
    return valid_first & ~sdc_onehot & ~at_zero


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


def last_valid_step(valid: torch.Tensor) -> torch.Tensor:
    """(...) index of the last True along the last axis of valid (..., T) (0 where none)."""
    steps = valid.shape[-1]
    return torch.where(valid.any(-1), steps - 1 - torch.argmax(valid.flip(-1).to(torch.int8), dim=-1), 0)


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
    """(xy (B, A, 2), yaw (B, A)) at arc length s (B, A); beyond the path's end the pose continues
    straight along the last logged yaw."""
    xy, yaw = path_poses(paths, s[..., None])
    return xy[..., 0, :], yaw[..., 0]


def path_poses(paths: Paths, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(xy (B, A, K, 2), yaw (B, A, K)) at K arc lengths s (B, A, K) per path, as `path_pose`."""
    p = paths.arc.shape[-1]
    beyond = (s - paths.length[..., None]).clamp(min=0.0)
    s = torch.minimum(s.clamp(min=0.0), paths.length[..., None])
    hi = torch.searchsorted(paths.arc.contiguous(), s.contiguous(), right=True)
    hi = torch.minimum(hi, (paths.count - 1).clamp(min=0)[..., None]).clamp(min=1 if p > 1 else 0)
    lo = (hi - 1).clamp(min=0)
    a0, a1 = torch.gather(paths.arc, 2, lo), torch.gather(paths.arc, 2, hi)
    span = a1 - a0
    u = torch.where(span > 1e-9, (s - a0) / span.clamp(min=1e-9), torch.zeros_like(s)).clamp(0.0, 1.0)
    g2 = lambda i: torch.gather(paths.xy, 2, i[..., None].expand(*i.shape, 2))  # noqa: E731
    xy = g2(lo) + u[..., None] * (g2(hi) - g2(lo))
    y0, y1 = torch.gather(paths.yaw, 2, lo), torch.gather(paths.yaw, 2, hi)
    yaw = wrap_angle(y0 + u * wrap_angle(y1 - y0))
    return xy + beyond[..., None] * torch.stack([torch.cos(yaw), torch.sin(yaw)], -1), yaw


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
    scalar_speed: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(has_lead, gap [m], v_lead [m/s]), each (B, A), for the objects marked `follower` (B, A);
    v_lead along the follower's heading, or the lead's scalar speed with scalar_speed=True.

    xy (B, A, 2), yaw, length, width (B, A), vel (B, A, 2), valid (B, A) at the current step.
    Valid objects are first compacted to the front of the slot axis and the slots beyond the
    largest valid count dropped (padding never leads or follows), then candidate pairs are
    filtered by bounding circles. exhaustive=True skips both (the reference for tests).
    """
    if exhaustive:
        return _find_leads(xy, yaw, vel, length, width, valid, follower, lookahead, True, scalar_speed)
    order, compact = _valid_first(valid, xy, yaw, vel, length, width, valid, follower)
    found = _find_leads(*compact, lookahead, False, scalar_speed)
    return _scatter_back(order, valid.shape[1], found, (0, 0, 0))  # type: ignore[return-value]


def _valid_first(valid: torch.Tensor, *tensors: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """(order (B, K), the tensors (B, A[, 2]) gathered to their valid slots first): K is the largest
    valid count of the batch, so padding slots drop out (they never lead or follow)."""
    b = valid.shape[0]
    keep = max(int(valid.sum(1).max()) if b else 0, 1)
    order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)[:, :keep]  # (B, K) valid first
    pick = lambda t: torch.gather(t, 1, order if t.dim() == 2 else order[..., None].expand(-1, -1, t.shape[-1]))  # noqa: E731
    return order, [pick(t) for t in tensors]


def _scatter_back(order: torch.Tensor, slots: int, values: tuple, fills: tuple) -> tuple:
    """Results on the compacted slots (B, K) back to (B, slots), `fills` elsewhere."""
    b = order.shape[0]
    return tuple(
        torch.full((b, slots), f, dtype=v.dtype, device=v.device).scatter(1, order, v)
        for v, f in zip(values, fills, strict=True)
    )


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
    scalar_speed: bool = False,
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
    v_lead = torch.linalg.vector_norm(vel[bi, li], dim=-1) if scalar_speed else vel[bi, li, 0] * c + vel[bi, li, 1] * s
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
    s: torch.Tensor,
    v: torch.Tensor,
    paths: Paths,
    has_lead,
    gap,
    v_lead,
    p: IdmParams,
    dt: float = DT,
    acc: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(s_new, v_new) (B, A) after one step along the paths (arc path following); `acc` replaces
    the IDM acceleration from the lead where given.

    Past the path's end (`p.path_end`): stop = 0 m/s at the end at once (ecd before issue 11);
    brake = keep going along the last yaw while slowing at b (or faster by IDM) to a stop;
    continue and leave = keep going at the IDM speed (leave: the simulator then drops the object).
    """
    acc = idm_acceleration(v, v_lead, gap, has_lead, p) if acc is None else acc
    v_new = torch.clamp(v + acc * dt, min=0.0)
    if p.path_end is PathEnd.STOP:
        s_new = torch.minimum(s + 0.5 * (v + v_new) * dt, paths.length)
        return s_new, torch.where(s_new >= paths.length, torch.zeros_like(v_new), v_new)
    if p.path_end is PathEnd.BRAKE:
        braking = torch.clamp(v - p.comfort_decel * dt, min=0.0)
        v_new = torch.where(s >= paths.length, torch.minimum(v_new, braking), v_new)
    return s + 0.5 * (v + v_new) * dt, v_new


def find_leads_boxes(
    xy: torch.Tensor,
    yaw: torch.Tensor,
    vel: torch.Tensor,
    length: torch.Tensor,
    width: torch.Tensor,
    valid: torch.Tensor,
    follower: torch.Tensor,
    lookahead: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Waymax's lead search (`_find_leads_boxes`), on the valid objects compacted to the front of
    the slot axis (padding never leads or follows); the lead slot is mapped back."""
    order, compact = _valid_first(valid, xy, yaw, vel, length, width, valid, follower)
    has, gap, v_lead, lead = _find_leads_boxes(*compact, lookahead)
    lead = torch.where(has, torch.gather(order, 1, lead.clamp(min=0)), lead)  # compact -> original slot
    return _scatter_back(order, valid.shape[1], (has, gap, v_lead, lead), (0, 0, 0, -1))  # type: ignore[return-value]


@dataclass(frozen=True)
class _Boxes:
    """The lead search's view of every object, each (B, A), or (P,) once gathered for pairs."""

    x: torch.Tensor  # centre [m]
    y: torch.Tensor
    cos: torch.Tensor  # of the heading
    sin: torch.Tensor
    half_length: torch.Tensor  # [m]
    half_width: torch.Tensor
    radius: torch.Tensor  # bounding circle [m]
    magnitude: torch.Tensor  # max(|x|, |y|) [m], for the rounding bound

    @classmethod
    def of(cls, xy, yaw, length, width) -> _Boxes:
        x, y = xy[..., 0], xy[..., 1]
        return cls(x, y, torch.cos(yaw), torch.sin(yaw), 0.5 * length, 0.5 * width, 0.5 * torch.hypot(length, width),
                   torch.maximum(x.abs(), y.abs()))  # fmt: skip

    def at(self, *index) -> _Boxes:
        """The same fields at an index (e.g. `at(bi, slot)`: (P,) of pairs)."""
        return _Boxes(*(getattr(self, f.name)[index] for f in fields(self)))

    def gather(self, slots: torch.Tensor) -> _Boxes:
        """(B, F) fields of the objects in `slots` (B, F)."""
        return _Boxes(*(torch.gather(getattr(self, f.name), 1, slots) for f in fields(self)))


def _find_leads_boxes(
    xy: torch.Tensor,
    yaw: torch.Tensor,
    vel: torch.Tensor,
    length: torch.Tensor,
    width: torch.Tensor,
    valid: torch.Tensor,
    follower: torch.Tensor,
    lookahead: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Waymax's lead search: (has_lead, gap [m], v_lead [m/s], lead slot), each (B, A).

    Boxes of the follower's size at k = 0, 1, ..., L m ahead along its yaw; the first k whose box
    overlaps another valid object gives gap = k (0.1 m for k = 0); v_lead is that object's scalar
    speed (the slowest among several hit by that box).

    The answer is that of a per-box bounding-circle test and separating-axis test on every
    (follower, object, k) (`_box_hits`, Waymax's reading), found without running them on most:
    1. broad phase, on the (B, followers, objects) grid: one batched matmul projects every
       object on each follower's axes; an object can only meet one of the boxes if it lies in the
       corridor they sweep, widened by the object's bounding radius and a margin;
    2. on those pairs, the four separating-axis slacks of all L + 1 boxes in closed form (in the
       follower's frame, the boxes differ only by their offset k along its heading): slack > eps
       on every axis is a sure hit, slack < -eps on some axis a sure miss, where eps bounds the
       rounding of the corner-based test (a safe over-estimate from the coordinates' magnitude
       and the boxes' sizes, so both tests agree outside that band);
    3. the corner-based test itself (`_box_hits`) only on the boxes in between (within eps of
       touching) that could still decide a follower's first box: at or below the smallest sure
       hit among its candidates.
    """
    b, a = valid.shape
    points = math.floor(lookahead) + 1
    boxes = _Boxes.of(xy, yaw, length, width)
    # Followers compacted to the front (the objects stay in their compacted slots).
    nf = max(int(follower.sum(1).max()) if b else 0, 1)
    fslot = torch.argsort((~follower).to(torch.int8), dim=1, stable=True)[:, :nf]  # (B, F) slot of each follower
    bi, fi, li = _corridor_pairs(boxes, valid, follower, fslot, length, width, lookahead)
    fo = fslot[bi, fi]  # the follower's slot of each pair
    first = _first_boxes(xy, yaw, length, width, boxes, bi, fi, fo, li, nf, lookahead)
    return _leads(vel, bi, fo, li, first, b, a, points, xy.dtype)


def _corridor_pairs(boxes: _Boxes, valid, follower, fslot, length, width, lookahead: float):
    """1. Broad phase: the (scenario, follower index, object slot) triples (P,) whose object lies in
    the corridor the follower's boxes sweep, widened by the object's radius and a margin."""
    a, nf = valid.shape[1], fslot.shape[1]
    points = math.floor(lookahead) + 1
    x, y, radius = boxes.x, boxes.y, boxes.radius
    unit = torch.finfo(x.dtype).eps
    is_f = torch.gather(follower, 1, fslot)
    # Error scale per scenario: coordinates' magnitude, the span of two boxes, the shortest side.
    seen = valid | follower
    zero, inf = torch.zeros_like(x), torch.full_like(x, math.inf)
    mag = torch.where(seen, boxes.magnitude, zero).amax(1)  # (B,)
    diag = torch.where(seen, 2.0 * radius, zero).amax(1)
    side = torch.where(seen, torch.minimum(length, width), inf).amin(1)
    eps_b = _slack_eps(mag + lookahead + 2.0 * diag, lookahead + 2.0 * diag, side, unit)  # (B,) >= any pair's eps
    margin = (1.01 * eps_b + 16.0 * unit * (mag + lookahead + diag + 1.0))[:, None]  # + the matmul's rounding
    # u along the follower's heading, n across it
    f = boxes.gather(fslot)
    kmid = 0.5 * (points - 1)
    nan = torch.full_like(f.x, math.nan)  # rows of padding followers (and, below, invalid objects) never pass
    along = torch.stack([f.cos, f.sin, torch.where(is_f, -(f.cos * f.x + f.sin * f.y + kmid), nan)], -1)
    across = torch.stack([-f.sin, f.cos, torch.where(is_f, f.sin * f.x - f.cos * f.y, nan)], -1)
    axes = torch.cat([along, across], 1)  # (B, 2F, 3)
    obj = torch.where(valid[..., None], torch.stack([x, y, torch.ones_like(x)], -1), math.nan)  # (B, A, 3)
    half = torch.cat([kmid + f.half_length, f.half_width], 1)[..., None]  # (B, 2F, 1)
    dist = torch.bmm(axes, obj.transpose(1, 2)).abs_().sub_(half)  # (B, 2F, A)
    inside = torch.maximum(dist[:, :nf], dist[:, nf:]) < (radius + margin)[:, None, :]  # (B, F, A)
    at = torch.nonzero(inside.view(-1))[:, 0]  # (cheaper than the (B, F, A) index triples)
    bi, fi, li = at // (nf * a), at // a % nf, at % a
    keep = torch.nonzero((fslot[bi, fi] != li) & is_f[bi, fi] & valid[bi, li])[:, 0]
    return bi[keep], fi[keep], li[keep]


def _first_boxes(xy, yaw, length, width, boxes: _Boxes, bi, fi, fo, li, nf: int, lookahead: float):
    """(P,) the first of each pair's boxes k = 0..L that overlaps the object (L + 1: none):
    2. closed-form separating-axis slacks of every box, in the follower's frame, decide the sure
    hits and misses; 3. the corner-based test (`_box_hits`) the boxes in between that could still
    be a follower's first."""
    points = math.floor(lookahead) + 1
    dtype, dev = xy.dtype, xy.device
    unit = torch.finfo(dtype).eps
    f, o = boxes.at(bi, fo), boxes.at(bi, li)
    c, s, al, aw, cj, sj, jl, jw = f.cos, f.sin, f.half_length, f.half_width, o.cos, o.sin, o.half_length, o.half_width
    rx, ry = o.x - f.x, o.y - f.y
    cd, sd = c * cj + s * sj, c * sj - s * cj  # cos, sin of the object's yaw relative to the follower's
    acd, asd = cd.abs(), sd.abs()
    k = torch.arange(points, dtype=dtype, device=dev)[:, None]
    slack = torch.minimum(
        torch.minimum(
            (al + jl * acd + jw * asd) - (rx * c + ry * s - k).abs(),  # follower's heading
            (jl + al * acd + aw * asd) - (rx * cj + ry * sj - k * cd).abs(),  # object's heading
        ),
        torch.minimum(
            (jw + al * asd + aw * acd) - (ry * cj - rx * sj + k * sd).abs(),  # object's side
            aw + jl * asd + jw * acd - (ry * c - rx * s).abs(),  # follower's side (the same for every box)
        ),
    )  # (K, P)
    pdiag = 2.0 * (f.radius + o.radius)
    side = torch.minimum(torch.minimum(al, aw), torch.minimum(jl, jw)) * 2.0
    eps = _slack_eps(torch.maximum(f.magnitude, o.magnitude) + lookahead + pdiag, lookahead + pdiag, side, unit)
    # First sure hit and first possible hit per pair (points: none), as points - max((slack > t) * (points - k)).
    rev = torch.arange(points, 0, -1, dtype=torch.int16 if points < 2**15 else torch.long, device=dev)[:, None]
    sure = points - ((slack > eps) * rev).amax(0).long()  # (P,)
    poss = slack > -eps  # (K, P): not a sure miss
    ff = bi * nf + fi
    bound = torch.full((xy.shape[0] * nf,), points, dtype=torch.long, device=dev)
    bound = bound.scatter_reduce(0, ff, sure, reduce="amin")
    # The corner test decides the boxes that are neither sure hits nor sure misses, below the pair's first sure
    # hit and at most the follower's smallest sure hit (above that, no box can be the follower's first).
    upto = torch.minimum(sure, bound[ff] + 1)
    some = torch.nonzero(points - (poss * rev).amax(0).long() < upto)[:, 0]  # pairs with such boxes
    kk = torch.arange(points, device=dev)[:, None]
    ke, pe = torch.nonzero(poss[:, some] & (kk < upto[some]), as_tuple=True)
    pe = some[pe]
    hit = _box_hits(xy, yaw, length, width, boxes.cos, boxes.sin, boxes.radius, bi[pe], fo[pe], li[pe], ke, lookahead)
    return sure.scatter_reduce(0, pe, torch.where(hit, ke, points), reduce="amin")


def _leads(vel, bi, fo, li, first, b: int, a: int, points: int, dtype):
    """Per follower slot (B, A): the nearest first box and, among the objects it hits, the slowest
    (ties: the lowest slot); (has_lead, gap, v_lead, lead slot)."""
    dev = vel.device
    flat = bi * a + fo
    nearest = torch.full((b * a,), points, dtype=torch.long, device=dev)
    nearest = nearest.scatter_reduce(0, flat, first, reduce="amin")
    at_first = (first == nearest[flat]) & (first < points)
    speed = torch.linalg.vector_norm(vel, dim=-1)
    # As before issue 27: the key orders by speed, then slot, only where speeds differ by more than a slot gap
    # / (a + 1) m/s; closer speeds can go to a faster object in a lower slot (Waymax takes the minimum speed).
    key = speed[bi, li] * (a + 1) + li.to(speed.dtype)
    best = torch.full((b * a,), float("inf"), dtype=speed.dtype, device=dev)
    best = best.scatter_reduce(0, flat, torch.where(at_first, key, math.inf), reduce="amin")
    won = at_first & (key == best[flat])
    pick = torch.full((b * a,), a, dtype=torch.long, device=dev)
    pick = pick.scatter_reduce(0, flat, torch.where(won, li, a), reduce="amin").view(b, a)  # a: none
    nearest = nearest.view(b, a)
    has = nearest < points
    gap_k = nearest.to(dtype)
    gap = torch.where(has, torch.where(gap_k == 0, torch.full_like(gap_k, MIN_GAP), gap_k), torch.zeros_like(gap_k))
    lead = torch.where(has, pick, torch.full_like(pick, -1))
    v_lead = torch.where(has, torch.gather(speed, 1, lead.clamp(min=0)), torch.zeros_like(gap))
    return has, gap, v_lead, lead


def _slack_eps(mag, span, side, unit: float):
    """A bound on how far the corner-based separating-axis test of `_box_hits` can err [m], for
    boxes whose coordinates are at most `mag` in magnitude, whose corners lie within `span` of each
    other, whose shortest side is `side`, in a float format of the given eps (`unit`): corners are
    off by a few units of mag, edge normals, their differences, turn by that over the side, which
    moves projections by as much over the span. 64x the first-order estimate; infinite for
    degenerate (zero-sized) boxes, so those always run the corner test."""
    return 64.0 * unit * (mag + 1.0) * (1.0 + span / side)


def _box_hits(xy, yaw, length, width, cos, sin, radius, bi, fi, li, k, lookahead: float) -> torch.Tensor:
    """(Q,) bool: follower fi's box k m ahead overlaps object li (scenario bi), each (Q,): Waymax's
    test, a bounding circle per box (and one per pair, over the whole look-ahead) before the
    separating-axis test on the corners."""
    d = torch.linalg.vector_norm(xy[bi, fi] - xy[bi, li], dim=-1)
    kf = k.to(xy.dtype)
    cx = xy[bi, fi, 0] + kf * cos[bi, fi]  # the box's centre
    cy = xy[bi, fi, 1] + kf * sin[bi, fi]
    near = (d <= lookahead + radius[bi, fi] + radius[bi, li]) & (
        torch.hypot(cx - xy[bi, li, 0], cy - xy[bi, li, 1]) <= radius[bi, fi] + radius[bi, li]
    )
    look = box_corners(cx, cy, yaw[bi, fi], length[bi, fi], width[bi, fi])  # (Q, 4, 2)
    other = box_corners(xy[bi, li, 0], xy[bi, li, 1], yaw[bi, li], length[bi, li], width[bi, li])
    return near & boxes_overlap(look, other)


def tangent_follow(
    xy: torch.Tensor,
    yaw: torch.Tensor,
    vel: torch.Tensor,
    v_idm: torch.Tensor,
    log_xy: torch.Tensor,
    log_yaw: torch.Tensor,
    log_valid: torch.Tensor,
    log_last: torch.Tensor,
    dt: float = DT,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Waymax's path following: (xy', yaw', vel') for objects at xy (..., 2), yaw (...), velocity
    vel (..., 2) whose IDM speed is v_idm (...); log_* (..., T, ...) their logged trajectories
    and log_last (...) the index of each one's last valid logged step (any leading shape: the
    simulator passes the controlled objects only, (N,)).

    The object moves (v + v_idm)/2·dt along its current yaw, is projected onto the line through the
    logged point nearest to where it got to, in that point's logged yaw direction, and takes that
    yaw. Its new velocity is v_idm along its *previous* yaw, except where that nearest point is
    within 5 cm of the last logged point or more than 5 m away: there the velocity is kept (so a
    parked car, whose every logged point is its last, creeps by v_idm·dt/2 a step and no more).
    """
    far = torch.finfo(xy.dtype).max
    heading = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)  # (..., 2)
    v = torch.linalg.vector_norm(vel, dim=-1)
    moved = xy + (0.5 * (v + v_idm) * dt)[..., None] * heading
    # Distances to the logged points as sqrt(fma(dy, dy, dx²)): the value torch.linalg.vector_norm gives all
    # but ~1 % of them (in the last bit), at a third of its cost (its reduction over pairs is slow). The two
    # can only pick different points where two are equidistant to within a rounding; ties go to the first.
    dx, dy = log_xy[..., 0] - moved[..., 0, None], log_xy[..., 1] - moved[..., 1, None]  # (..., T)
    dist = torch.where(log_valid, torch.addcmul(dx * dx, dy, dy).sqrt_(), far)
    d_near, i_near = dist.min(dim=-1)
    pick = lambda i: torch.gather(log_xy, -2, i[..., None, None].expand(*i.shape, 1, 2))[..., 0, :]  # noqa: E731
    q, q_last = pick(i_near), pick(log_last)
    d_near = torch.where(d_near < far, torch.linalg.vector_norm(q - moved, dim=-1), d_near)  # the norm, as before
    psi = torch.gather(log_yaw, -1, i_near[..., None])[..., 0]
    hold = (torch.linalg.vector_norm(q_last - q, dim=-1) < END_OF_LOG) | (d_near > OFF_LOG_HOLD)
    tangent = torch.stack([torch.cos(psi), torch.sin(psi)], -1)
    xy_new = q + ((moved - q) * tangent).sum(-1, keepdim=True) * tangent
    vel_new = torch.where(hold[..., None], vel, v_idm[..., None] * heading)
    return xy_new, psi, vel_new
