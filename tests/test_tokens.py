"""The tokeniser against a per-scenario loop reference and hand-made scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model.tokens import TOKEN_TYPES, TokenLayout, _fit, _nearest, observe, tokenise
from pipeline.store.loader import ScenarioStore
from sim.config import SimConfig
from sim.env import Simulator
from sim.scenario import RectSegments


def _loop_reference(layout, ego_pose, ego_size, ego_speed, route, edges, obj_pose, obj_size, obj_speed, obj_valid):
    """Plain Python per scenario: transform, filter, sort by (distance, slot), pad."""
    b = ego_pose.shape[0]
    out = np.zeros((b, layout.num_tokens, 7), np.float64)
    mask = np.zeros((b, layout.num_tokens), bool)
    sl = layout.slices()
    for i in range(b):
        ex, ey, eyaw = (float(v) for v in ego_pose[i])
        c, s = math.cos(eyaw), math.sin(eyaw)

        def frame(x, y, yaw, ex=ex, ey=ey, eyaw=eyaw, c=c, s=s):
            dx, dy = x - ex, y - ey
            return c * dx + s * dy, -s * dx + c * dy, (yaw - eyaw + math.pi) % (2 * math.pi) - math.pi

        if layout.ego:
            out[i, 0] = [TOKEN_TYPES["ego"], 0, 0, ego_size[i, 1], ego_size[i, 0], 0, ego_speed[i]]
            mask[i, 0] = True
        segs = [
            (k, *frame(*route.rect[i, k, [0, 1, 4]].tolist())) for k in range(route.rect.shape[1]) if route.valid[i, k]
        ]
        if segs:
            near = min(segs, key=lambda q: (math.hypot(q[1], q[2]), q[0]))[0]
            near_index = int(route.index[i, near])
            chosen = [q for q in segs if int(route.index[i, q[0]]) >= near_index - layout.route_behind][
                : layout.max_route
            ]
            for j, (k, x, y, yaw) in enumerate(chosen):
                w, h = route.rect[i, k, 2], route.rect[i, k, 3]
                out[i, sl["route"].start + j] = [TOKEN_TYPES["route"], x, y, w, h, yaw, route.index[i, k]]
                mask[i, sl["route"].start + j] = True
        cands = []
        for k in range(edges.rect.shape[1]):
            if edges.valid[i, k]:
                x, y, yaw = frame(*edges.rect[i, k, [0, 1, 4]].tolist())
                if abs(x) <= layout.fov_x and abs(y) <= layout.fov_y:
                    cands.append((math.hypot(x, y), k, x, y, yaw))
        for j, (_, k, x, y, yaw) in enumerate(sorted(cands)[: layout.max_road]):
            w, h = edges.rect[i, k, 2], edges.rect[i, k, 3]
            out[i, sl["road"].start + j] = [TOKEN_TYPES["road"], x, y, w, h, yaw, edges.index[i, k]]
            mask[i, sl["road"].start + j] = True
        cands = []
        for a in range(obj_pose.shape[1]):
            if obj_valid[i, a]:
                x, y, yaw = frame(*obj_pose[i, a].tolist())
                if abs(x) <= layout.fov_x and abs(y) <= layout.fov_y:
                    cands.append((math.hypot(x, y), a, x, y, yaw))
        for j, (_, a, x, y, yaw) in enumerate(sorted(cands)[: layout.max_agents]):
            out[i, sl["agent"].start + j] = [
                TOKEN_TYPES["agent"],
                x,
                y,
                obj_size[i, a, 1],
                obj_size[i, a, 0],
                yaw,
                obj_speed[i, a],
            ]
            mask[i, sl["agent"].start + j] = True
    return out, mask


@pytest.mark.parametrize("dynamics", ["bicycle", "delta"])
def test_tokens_match_the_loop_reference_along_a_rollout(synth_store, dynamics):
    store = ScenarioStore(synth_store)
    sc = store.load("train", store.ids("train"))
    sim = Simulator(sc, SimConfig(dynamics="bicycle", end_on_arrival=False))
    layout = TokenLayout.for_dynamics(dynamics, max_road=12, max_agents=6)  # small caps: truncation is exercised
    state = sim.reset()
    for step in range(0, 60):
        if step % 20 == 0:
            tok = observe(sim, state, layout)
            b, s = sim.bidx, sim.sdc
            speed = torch.linalg.vector_norm(state.vel, dim=-1)
            args = (
                layout,
                torch.stack([state.xyz[b, s, 0], state.xyz[b, s, 1], state.yaw[b, s]], -1).double(),
                torch.stack([sim.length[b, s], sim.width[b, s]], -1),
                speed[b, s],
                sc.route,
                sc.road_edges,
                torch.cat([state.xyz[..., :2], state.yaw[..., None]], -1).double(),
                torch.stack([sim.length, sim.width], -1),
                speed,
                state.valid & ~sim.sdc_onehot,
            )
            want, want_mask = _loop_reference(*args)
            assert torch.equal(tok.mask, torch.tensor(want_mask))
            assert np.allclose(tok.values.numpy(), want, atol=1e-4)
            assert tok.mask[:, layout.slices()["road"]].sum() > 0 and tok.mask[:, layout.slices()["agent"]].sum() > 0
            rows = torch.tensor([sim.batch - 1, 0, sim.batch - 1])  # some rows alone, in any order, repeated
            some = observe(sim, state, layout, rows)
            assert torch.equal(some.values, tok.values[rows]) and torch.equal(some.mask, tok.mask[rows])
        state, _ = sim.step(state, torch.tensor([[0.3, 0.02]]).expand(sim.batch, 2))


def test_hand_scene():
    layout = TokenLayout(max_route=3, max_road=2, max_agents=2)
    ego = torch.tensor([[10.0, 5.0, math.pi / 2]])  # heading +y
    route = RectSegments(
        rect=torch.tensor([[[10.0, y, 2.0, 10.0, math.pi / 2] for y in (0.0, 10.0, 20.0)]]),
        index=torch.tensor([[0, 1, 2]]), valid=torch.ones(1, 3, dtype=torch.bool),
    )  # fmt: skip
    edges = RectSegments(
        rect=torch.tensor([[[12.0, 5.0, 0.5, 4.0, math.pi / 2], [10.0, 60.0, 0.5, 4.0, 0.0]]]),
        index=torch.tensor([[0, 1]]), valid=torch.ones(1, 2, dtype=torch.bool),
    )  # fmt: skip
    objs = torch.tensor([[[10.0, 15.0, math.pi / 2], [30.0, 5.0, 0.0], [9.0, 5.0, 0.0]]])
    valid = torch.tensor([[True, True, False]])
    tok = tokenise(layout, ego, torch.tensor([[4.5, 2.0]]), torch.tensor([7.0]), route, edges, objs,
                   torch.full((1, 3, 2), 4.0), torch.tensor([[3.0, 1.0, 0.0]]), valid)  # fmt: skip
    v, m = tok.values[0], tok.mask[0]
    assert v[0].tolist() == [3, 0, 0, 2.0, 4.5, 0, 7.0] and m[0]
    # Route: nearest segment is index 0 or 1 (both 5 m away; the first wins), kept from there on.
    assert m[1:4].tolist() == [True, True, True]
    assert v[1:4, 6].tolist() == [0, 1, 2]
    assert v[2, 1:3].tolist() == pytest.approx([5.0, 0.0], abs=1e-5)  # (10, 10) is 5 m ahead
    # Road: (12, 5) is 2 m to the right; (10, 60) is 55 m ahead, outside the 40 m view.
    assert m[4:6].tolist() == [True, False]
    assert v[4, 1:3].tolist() == pytest.approx([0.0, -2.0], abs=1e-5) and v[4, 5] == pytest.approx(0.0, abs=1e-6)
    # Agents: (10, 15) is 10 m ahead; (30, 5) is 20 m to the right: outside |y| <= 10; slot 2 invalid.
    assert m[6:8].tolist() == [True, False]
    assert v[6].tolist() == pytest.approx([2, 10.0, 0.0, 4.0, 4.0, 0.0, 3.0], abs=1e-5)
    assert (v[~m] == 0).all()


def test_nearest_by_top_k_is_the_stable_sort():
    """`_nearest` (top-k on one int64 key when k is small) gives the first k of a stable sort, on
    rows with many ties, inf and NaN distances, and k below, near and above the row length."""
    torch.manual_seed(0)
    for trial in range(150):
        b, n, k = 5, int(torch.randint(1, 400, ())), int(torch.randint(1, 80, ()))
        dist = torch.randint(0, 5, (b, n)).float() * float(torch.rand(())) * 10  # many ties
        dist[torch.rand(b, n) < 0.05] = float("inf")
        if trial % 5 == 0:
            dist[0, :3] = float("nan")
        keep = torch.rand(b, n) < 0.7
        want = _fit(torch.sort(dist.masked_fill(~keep, float("inf")), dim=1, stable=True).indices, keep, k)
        got = _nearest(dist, keep, k)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]), (trial, n, k)
