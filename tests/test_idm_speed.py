"""Waymax-mode IDM made cheaper with the same answers (issue 27): the lead search of `find_leads_boxes`
(broad phase + closed-form separating-axis slacks + the corner test near the boundary) against the
implementation it replaced, kept here verbatim as the reference, and against a loop over shapely
polygons; `tangent_follow`'s nearest-point search against its former vector-norm form."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

import sim.idm as idm
from sim.idm import MIN_GAP, _scatter_back, _valid_first, find_leads_boxes, tangent_follow
from sim.overlap import box_corners, boxes_overlap


def _reference_core(xy, yaw, vel, length, width, valid, follower, lookahead):
    """`_find_leads_boxes` before issue 27: a bounding-circle test per pair and per box, then the
    separating-axis test on (pairs, 11 boxes)."""
    b, a = valid.shape
    points = math.floor(lookahead) + 1
    cos, sin = torch.cos(yaw), torch.sin(yaw)
    radius = 0.5 * torch.hypot(length, width)
    d = torch.linalg.vector_norm(xy[:, :, None] - xy[:, None, :], dim=-1)
    pair = follower[:, :, None] & valid[:, None, :] & ~torch.eye(a, dtype=torch.bool, device=xy.device)[None]
    pair &= d <= lookahead + radius[:, :, None] + radius[:, None, :]
    bi, fi, li = torch.nonzero(pair, as_tuple=True)
    k = torch.arange(points, dtype=xy.dtype, device=xy.device)  # (K,)
    cx = xy[bi, fi, 0][:, None] + k * cos[bi, fi][:, None]  # (P, K) box centres
    cy = xy[bi, fi, 1][:, None] + k * sin[bi, fi][:, None]
    near = (
        torch.hypot(cx - xy[bi, li, 0][:, None], cy - xy[bi, li, 1][:, None])
        <= (radius[bi, fi] + radius[bi, li])[:, None]
    )
    pi, ki = torch.nonzero(near, as_tuple=True)
    f = lambda t: t[bi[pi], fi[pi]]  # noqa: E731
    look = box_corners(cx[pi, ki], cy[pi, ki], f(yaw), f(length), f(width))  # (Q, 4, 2)
    j = li[pi]
    other = box_corners(xy[bi[pi], j, 0], xy[bi[pi], j, 1], yaw[bi[pi], j], length[bi[pi], j], width[bi[pi], j])
    hit = torch.zeros_like(near)
    hit[pi, ki] = boxes_overlap(look, other)  # (P, K)
    first = torch.where(hit.any(1), torch.argmax(hit.to(torch.int8), dim=1), torch.full_like(li, points))
    flat = bi * a + fi
    nearest = torch.full((b * a,), points, dtype=torch.long, device=xy.device)
    nearest = nearest.scatter_reduce(0, flat, first, reduce="amin")
    at_first = (first == nearest[flat]) & (first < points)
    speed = torch.linalg.vector_norm(vel, dim=-1)
    key = speed[bi, li] * (a + 1) + li.to(speed.dtype)
    best = torch.full((b * a,), float("inf"), dtype=speed.dtype, device=xy.device)
    best = best.scatter_reduce(0, flat[at_first], key[at_first], reduce="amin")
    pick = torch.full((b * a,), -1, dtype=torch.long, device=xy.device)
    won = at_first & (key == best[flat])
    pick = pick.scatter_reduce(0, flat[won], li[won], reduce="amin", include_self=False).view(b, a)
    nearest = nearest.view(b, a)
    has = nearest < points
    gap_k = nearest.to(xy.dtype)
    gap = torch.where(has, torch.where(gap_k == 0, torch.full_like(gap_k, MIN_GAP), gap_k), torch.zeros_like(gap_k))
    lead = torch.where(has, pick, torch.full_like(pick, -1))
    v_lead = torch.where(has, torch.gather(speed, 1, lead.clamp(min=0)), torch.zeros_like(gap))
    return has, gap, v_lead, lead


def reference_find_leads_boxes(xy, yaw, vel, length, width, valid, follower, lookahead):
    """`find_leads_boxes` before issue 27 (the compaction is unchanged)."""
    order, compact = _valid_first(valid, xy, yaw, vel, length, width, valid, follower)
    has, gap, v_lead, lead = _reference_core(*compact, lookahead)
    lead = torch.where(has, torch.gather(order, 1, lead.clamp(min=0)), lead)
    return _scatter_back(order, valid.shape[1], (has, gap, v_lead, lead), (0, 0, 0, -1))


def shapely_first_boxes(xy, yaw, length, width, valid, follower, lookahead):
    """The same search as a plain loop over shapely polygons (positive-area overlap, no culling):
    {(scenario, follower): (k, the objects its box k overlaps)} for the first k with any."""
    b, a = valid.shape
    xy, yaw, length, width = (t.double().numpy() for t in (xy, yaw, length, width))

    def poly(x, y, psi, ln, wd):
        return Polygon(box_corners(*(torch.tensor(v, dtype=torch.float64) for v in (x, y, psi, ln, wd))).numpy())

    out = {}
    for s in range(b):
        boxes = {j: poly(*xy[s, j], yaw[s, j], length[s, j], width[s, j]) for j in range(a) if valid[s, j]}
        for i in np.flatnonzero(follower[s].numpy()):
            u = np.array([math.cos(yaw[s, i]), math.sin(yaw[s, i])])
            for k in range(math.floor(lookahead) + 1):
                look = poly(*(xy[s, i] + k * u), yaw[s, i], length[s, i], width[s, i])
                hits = [j for j, box in boxes.items() if j != i and look.intersection(box).area > 0]
                if hits:
                    out[s, int(i)] = (k, hits)
                    break
    return out


def _random_config(g: torch.Generator, trial: int, dtype=torch.float32):
    """Dense random scenes: overlapping boxes, random yaws and sizes, invalid objects (some of them
    followers), equal speeds; every fourth an axis-aligned integer grid, where boxes touch exactly,
    and every fourth (from the third) objects that touch a box of another, or miss or overlap it by
    1e-7..1e-3 m, at any yaw."""
    b, a = 3, int(torch.randint(2, 30, (1,), generator=g))
    off = (0.0, 4000.0, -300.0)[trial % 3]  # WOMD coordinates reach thousands of metres
    r = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    if trial % 4 == 0:
        xy = torch.randint(0, 16, (b, a, 2), generator=g).double() * 0.5 + off
        yaw = torch.randint(0, 4, (b, a), generator=g).double() * (math.pi / 2) * (trial % 8 == 0)
        length = torch.randint(1, 9, (b, a), generator=g).double() * 0.5
        width = torch.randint(1, 5, (b, a), generator=g).double() * 0.5
    else:
        xy = r(b, a, 2) * (2.0 + 50.0 * float(r(1))) + off
        yaw = (r(b, a) - 0.5) * 2 * math.pi
        length, width = r(b, a) * 5.0 + 0.3, r(b, a) * 2.0 + 0.2
    if trial % 4 == 2:  # every other object just touching the box k of the one before, ahead or beside it
        k = torch.randint(0, 12, (b, a), generator=g).double()
        ahead = torch.rand(b, a, generator=g) < 0.5
        nudge = (torch.randint(-1, 2, (b, a), generator=g) * 10.0 ** -torch.randint(3, 8, (b, a), generator=g)).double()
        yaw[:, 1::2] = yaw[:, 0:-1:2] + torch.randint(0, 4, yaw[:, 1::2].shape, generator=g) * (math.pi / 2)
        u = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
        n = torch.stack([-u[..., 1], u[..., 0]], -1)
        turned = torch.remainder(torch.round((yaw - yaw.roll(1, 1)) / (math.pi / 2)), 2) == 1  # across: sizes swap
        along = torch.where(turned, width, length)
        across = torch.where(turned, length, width)
        f_len, f_wid = length.roll(1, 1), width.roll(1, 1)
        ahead_at = (k + 0.5 * (f_len + along) + nudge)[..., None] * u.roll(1, 1)
        beside_at = k[..., None] * u.roll(1, 1) + (0.5 * (f_wid + across) + nudge)[..., None] * n.roll(1, 1)
        at = xy.roll(1, 1) + torch.where(ahead[..., None], ahead_at, beside_at)
        xy[:, 1::2] = at[:, 1::2]
    if trial % 7 == 0:
        width[0, 0] = 0.0  # a degenerate box
    vel = torch.randint(0, 3, (b, a, 2), generator=g).double() if trial % 2 else torch.randn(b, a, 2, generator=g)
    valid = r(b, a) < 0.8
    follower = (r(b, a) < 0.7) & (valid | (trial % 3 == 0))
    lookahead = (10.0, 10.5, 3.0, 25.0, 1.5)[trial % 5]
    cast = lambda t: t.to(dtype)  # noqa: E731
    return (cast(xy), cast(yaw), cast(vel), cast(length), cast(width), valid, follower, lookahead)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_box_lead_search_equals_the_former_implementation(dtype, monkeypatch):
    g = torch.Generator().manual_seed(27)
    decided, candidates, leads = [], [], 0
    box_hits = idm._box_hits

    def counting(*args):
        decided.append(len(args[-2]))  # boxes the corner test decided
        return box_hits(*args)

    monkeypatch.setattr(idm, "_box_hits", counting)
    for trial in range(160):
        cfg = _random_config(g, trial, dtype)
        want = reference_find_leads_boxes(*cfg)
        got = find_leads_boxes(*cfg)
        for name, w, h in zip(("has", "gap", "v_lead", "lead"), want, got, strict=True):
            assert w.dtype == h.dtype and torch.equal(w, h), (trial, name)
        leads += int(want[0].sum())
        candidates.append(int(cfg[6].sum()) * cfg[0].shape[1] * (math.floor(cfg[7]) + 1))
    # The closed form decided most boxes; the corner test still ran where it could not.
    assert leads > 500 and sum(decided) > 0 and sum(decided) < 0.05 * sum(candidates)


def test_box_lead_search_matches_shapely():
    g = torch.Generator().manual_seed(11)
    for trial in range(1, 24, 2):  # random yaws and sizes (float64, off the integer grid)
        xy, yaw, vel, length, width, valid, follower, lookahead = _random_config(g, trial, torch.float64)
        follower &= valid  # as the simulator has them
        has, gap, v_lead, lead = find_leads_boxes(xy, yaw, vel, length, width, valid, follower, lookahead)
        want = shapely_first_boxes(xy, yaw, length, width, valid, follower, lookahead)
        assert {(s, i) for s, i in torch.nonzero(has).tolist()} == set(want), trial
        speed = torch.linalg.vector_norm(vel, dim=-1)
        for (s, i), (k, hits) in want.items():
            assert float(gap[s, i]) == max(k, MIN_GAP) and int(lead[s, i]) in hits
            assert float(v_lead[s, i]) == float(speed[s, lead[s, i]])
            # The slowest of the objects that box hits, as far as the search's key speed * (A + 1) + slot
            # (A: the compacted slot count) orders them: speeds closer than a slot gap / (A + 1) are not
            # told apart (as before issue 27; Waymax takes the exact minimum).
            assert float(v_lead[s, i]) - float(speed[s, hits].min()) <= (xy.shape[1] - 1) / (xy.shape[1] + 1)


def _lane(rows, lookahead=10.0):
    """One scenario of axis-aligned boxes (x, y, yaw, length, width, speed, valid, follower)."""
    t = torch.tensor([r[:6] for r in rows], dtype=torch.float32)
    xy, yaw, length, width = t[None, :, :2], t[None, :, 2], t[None, :, 3], t[None, :, 4]
    vel = torch.stack([t[:, 5], torch.zeros_like(t[:, 5])], -1)[None]
    valid = torch.tensor([[r[6] for r in rows]])
    follower = torch.tensor([[r[7] for r in rows]])
    return xy, yaw, vel, length, width, valid, follower, lookahead


@pytest.mark.parametrize(
    ("lead_x", "lead_y", "lead_len"),
    [(9.0, 0.0, 4.0), (8.9, 0.0, 4.0), (9.1, 0.0, 4.0), (4.0, 0.0, 4.0), (3.99, 0.0, 4.0), (14.0, 0.0, 4.0),
     (13.99, 0.0, 4.0), (17.0, 0.0, 10.0), (16.9, 0.0, 10.0), (-3.99, 0.0, 4.0), (6.0, 2.0, 4.0), (6.0, 1.99, 4.0)],
)  # fmt: skip
def test_boxes_touching_exactly_do_not_count(lead_x, lead_y, lead_len):
    # Follower 4 m x 2 m at the origin: box k spans [k - 2, k + 2] x [-1, 1]; a lead 2 m wide
    # spanning [x - len/2, x + len/2] x [y - 1, y + 1] is first overlapped (positive area, so
    # boxes that only touch do not count) by the smallest k > x - len/2 - 2, if k <= 10 and |y| < 2.
    rows = [(0.0, 0.0, 0.0, 4.0, 2.0, 5.0, True, True), (lead_x, lead_y, 0.0, lead_len, 2.0, 3.0, True, False)]
    cfg = _lane(rows)
    has, gap, v_lead, lead = find_leads_boxes(*cfg)
    for w, h in zip(reference_find_leads_boxes(*cfg), (has, gap, v_lead, lead), strict=True):
        assert torch.equal(w, h)
    x = float(torch.tensor(lead_x, dtype=torch.float32))  # the float32 value the search sees
    first = max(math.floor(x - 0.5 * lead_len - 2.0) + 1, 0)
    if first > 10 or abs(float(torch.tensor(lead_y, dtype=torch.float32))) >= 2.0:
        assert not bool(has[0, 0]) and int(lead[0, 0]) == -1 and float(gap[0, 0]) == 0.0
    else:
        assert bool(has[0, 0]) and int(lead[0, 0]) == 1 and float(v_lead[0, 0]) == 3.0
        assert float(gap[0, 0]) == pytest.approx(max(first, MIN_GAP))


def test_lead_ties_no_lead_and_invalid_objects():
    rows = [
        (0.0, 0.0, 0.0, 4.0, 2.0, 9.0, True, True),  # 0: follower
        (8.0, 0.5, 0.0, 4.0, 2.0, 4.0, True, False),  # 1: first hit by box 5 (lane's left half)
        (8.0, -0.5, 0.0, 4.0, 2.0, 4.0, True, False),  # 2: the same box, the same speed: slot 1 wins
        (7.0, 0.0, 0.0, 4.0, 2.0, 0.5, False, False),  # 3: invalid, nearer: ignored
        (60.0, 0.0, 0.0, 4.0, 2.0, 0.0, True, True),  # 4: follower with nothing ahead
        (40.0, 30.0, 0.0, 4.0, 2.0, 0.0, True, True),  # 5: follower, lead 6 faster than lead 7 at box 3
        (47.0, 30.6, 0.0, 4.0, 2.0, 6.0, True, False),
        (47.0, 29.4, 0.0, 4.0, 2.0, 2.0, True, False),
    ]
    cfg = _lane(rows)
    has, gap, v_lead, lead = find_leads_boxes(*cfg)
    for w, h in zip(reference_find_leads_boxes(*cfg), (has, gap, v_lead, lead), strict=True):
        assert torch.equal(w, h)
    assert has[0].tolist() == [True, False, False, False, False, True, False, False]
    assert lead[0].tolist() == [1, -1, -1, -1, -1, 7, -1, -1]
    assert gap[0, 0] == 5.0 and gap[0, 5] == 4.0 and v_lead[0, 5] == 2.0


def test_box_lead_search_on_no_objects_and_no_followers():
    g = torch.Generator().manual_seed(3)
    xy, yaw, vel, length, width, valid, follower, lookahead = _random_config(g, 1)
    for v, f in ((valid, torch.zeros_like(follower)), (torch.zeros_like(valid), follower & False)):
        has, gap, v_lead, lead = find_leads_boxes(xy, yaw, vel, length, width, v, f, lookahead)
        assert not has.any() and (lead == -1).all() and not gap.any() and not v_lead.any()
    none = find_leads_boxes(xy[:0], yaw[:0], vel[:0], length[:0], width[:0], valid[:0], follower[:0], lookahead)
    assert all(t.shape == (0, xy.shape[1]) for t in none)


def test_box_lead_search_does_not_depend_on_threads():
    g = torch.Generator().manual_seed(5)
    cfgs = [_random_config(g, t) for t in range(1, 40, 3)]
    threads = torch.get_num_threads()
    try:
        outs = []
        for n in (1, 2):
            torch.set_num_threads(n)
            outs.append([find_leads_boxes(*c) for c in cfgs])
    finally:
        torch.set_num_threads(threads)
    for one, two in zip(*outs, strict=True):
        assert all(torch.equal(p, q) for p, q in zip(one, two, strict=True))


def _reference_tangent_follow(xy, yaw, vel, v_idm, log_xy, log_yaw, log_valid, log_last, dt=0.1):
    """`tangent_follow` before issue 27: vector norms to every logged point."""
    far = torch.finfo(xy.dtype).max
    heading = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
    v = torch.linalg.vector_norm(vel, dim=-1)
    moved = xy + (0.5 * (v + v_idm) * dt)[..., None] * heading
    dist = torch.linalg.vector_norm(log_xy - moved[..., None, :], dim=-1)
    dist = torch.where(log_valid, dist, torch.full_like(dist, far))
    d_near, i_near = dist.min(dim=-1)
    pick = lambda i: torch.gather(log_xy, -2, i[..., None, None].expand(*i.shape, 1, 2))[..., 0, :]  # noqa: E731
    q, q_last = pick(i_near), pick(log_last)
    psi = torch.gather(log_yaw, -1, i_near[..., None])[..., 0]
    hold = (torch.linalg.vector_norm(q_last - q, dim=-1) < idm.END_OF_LOG) | (d_near > idm.OFF_LOG_HOLD)
    tangent = torch.stack([torch.cos(psi), torch.sin(psi)], -1)
    xy_new = q + ((moved - q) * tangent).sum(-1, keepdim=True) * tangent
    vel_new = torch.where(hold[..., None], vel, v_idm[..., None] * heading)
    return xy_new, psi, vel_new


def test_tangent_follow_equals_the_former_implementation():
    g = torch.Generator().manual_seed(8)
    n, t = 400, 91
    steps = torch.rand(n, t, 2, generator=g) * 2.0 - 0.5
    log = torch.cumsum(steps, 1) + torch.rand(n, 1, 2, generator=g) * 400.0  # wandering paths
    log[: n // 4] = log[: n // 4, :1]  # parked: every logged point the same (ties: the first wins)
    log[n // 4 : n // 2, 40:] = log[n // 4 : n // 2, 40:41]  # stop half-way (ties among the later points)
    full = torch.cat([log, torch.rand(n, t, 1, generator=g)], -1)  # as the simulator passes it: xyz[..., :2]
    log_xy, log_yaw = full[..., :2], torch.rand(n, t, generator=g) * 6.0 - 3.0
    log_valid = torch.rand(n, t, generator=g) < 0.9
    log_valid[-5:] = False  # no valid point at all
    log_last = torch.randint(0, t, (n,), generator=g)
    i = torch.randint(0, t, (n,), generator=g)
    xy = log[torch.arange(n), i] + torch.randn(n, 2, generator=g) * torch.tensor([0.5, 8.0])[torch.arange(n) % 2, None]
    yaw, vel = torch.rand(n, generator=g) * 6.0 - 3.0, torch.randn(n, 2, generator=g) * 5.0
    v_idm = torch.rand(n, generator=g) * 10.0
    # Two logged points one float apart, far from the object (as in a synthetic scenario): the norms tie, so the
    # first one is the nearest (so its yaw, here unlike the other's, is the one taken).
    tie = slice(-15, -5)
    log_xy[tie, 56:58] = torch.tensor([[65.6156997680664, 237.10121154785156], [65.61570739746094, 237.10121154785156]])
    log_valid[tie] = False
    log_valid[tie, 56:58] = True
    log_yaw[tie, 57] = log_yaw[tie, 56] + 0.5
    xy[tie] = torch.tensor([[60.0, 200.0]]) + torch.rand(10, 2, generator=g)
    args = (xy, yaw, vel, v_idm, log_xy, log_yaw, log_valid, log_last)
    want = _reference_tangent_follow(*args)
    assert torch.equal(want[1][tie], log_yaw[tie, 56])
    for w, h in zip(want, tangent_follow(*args), strict=True):
        assert torch.equal(w, h)
    for w, h in zip(_reference_tangent_follow(*args), tangent_follow(*(a.contiguous() for a in args)), strict=True):
        assert torch.equal(w, h)
