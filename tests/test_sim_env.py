"""The simulator's reset/step semantics, checked against the log, loops and independent geometry."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import shapely
import torch
from simkit import FixedActionPlanner, constant_speed_track, edge_line, make_scenario

from pipeline.store.loader import ScenarioStore
from sim.closed_loop import episode_flags, rates, rollout
from sim.config import RewardConfig, SimConfig
from sim.env import NO_STEP, Simulator
from sim.errors import UserError
from sim.offroad import offroad as exhaustive_offroad
from sim.offroad import road_edge_mask
from sim.overlap import box_corners
from sim.planners import ConstantVelocityPlanner, ExpertPlanner
from sim.reward_terms import StepFacts, carl_reward


def _load(store, split):
    s = ScenarioStore(store)
    return s.load(split, s.ids(split))


@pytest.fixture(scope="module")
def synth(synth_store):
    return _load(synth_store, "train")


@pytest.fixture(scope="module")
def womd(womd_store):
    return _load(womd_store, "val")


def _sdc_log(sim, t):
    return sim.scenario.log.xyz[sim.bidx, sim.sdc, t]


def test_reset_copies_the_log_at_the_first_step(synth):
    sim = Simulator(synth)
    state = sim.reset()
    assert state.t.tolist() == [10] * synth.batch_size
    assert torch.equal(state.xyz, synth.log.xyz[:, :, 10])
    assert torch.equal(state.valid, synth.log.valid[:, :, 10])
    assert not state.done.any()
    x0 = state.xyz[sim.bidx, sim.sdc, :2]
    complete = (sim.route.length < 0.5) | (torch.linalg.vector_norm(x0 - sim.route.end, dim=-1) <= 3.0)
    assert torch.equal(state.progress, complete.float())  # 0 at the start unless nothing is left to do


@pytest.mark.parametrize("agents", ["log", "reactive"])
def test_delta_expert_reproduces_the_log_and_others_replay_it(synth, agents):
    sim = Simulator(synth, SimConfig(dynamics="delta", agents=agents, end_on_arrival=False))
    state = sim.reset()
    others = ~sim.sdc_onehot & ~sim.idm_mask
    for _ in range(80):
        state, _ = sim.step(state, sim.expert_action(state))
        t = int(state.t[0])
        assert torch.allclose(state.xyz[sim.bidx, sim.sdc, :2], _sdc_log(sim, t)[:, :2], atol=1e-3)
        log = synth.log
        assert torch.equal(state.xyz[others], log.xyz[:, :, t][others])
        assert torch.equal(state.valid[others], log.valid[:, :, t][others])
        assert state.valid[sim.idm_mask].all()  # controlled objects that are valid stay valid
    assert state.t.tolist() == [90] * synth.batch_size and state.done.all()
    assert (state.progress == 1).all()  # the log reaches its route's end
    if agents == "log":
        assert not state.offroad.any() and not state.collision.any()


def test_expert_on_synthetic_logs_has_no_offroad_or_collision(synth_store):
    for split in ("train", "val"):
        sc = _load(synth_store, split)
        for dynamics in ("delta", "bicycle"):
            r = rollout(Simulator(sc, SimConfig(dynamics=dynamics)), ExpertPlanner(dynamics))
            flags = episode_flags(r.final)
            assert not r.steps["overlap"].any() and not r.steps["offroad"].any(), (split, dynamics)
            assert rates(flags, "end-at-arrival")["AR"] == 100.0
            full = episode_flags(rollout(Simulator(sc, SimConfig(dynamics=dynamics, end_on_arrival=False)),
                                         ExpertPlanner(dynamics)).final)  # fmt: skip
            assert rates(full)["AR[95:75]"] == 100.0 and (full["steps"] == 80).all()
            if dynamics == "bicycle":
                assert float(r.steps["log_divergence"].max()) < 2.0


@pytest.mark.slow  # seconds: left out of the quick tier
def test_expert_on_the_real_sample(womd):
    """Per-step SDC overlap/offroad of the expert on real WOMD (printed with -s; values asserted)."""
    report = {}
    for dynamics in ("delta", "bicycle"):
        r = rollout(Simulator(womd, SimConfig(dynamics=dynamics, end_on_arrival=False)), ExpertPlanner(dynamics))
        st = r.steps
        report[dynamics] = {
            "overlap_steps": int(st["overlap"].sum()),
            "offroad_steps": int(st["offroad"].sum()),
            "max_divergence_m": float(st["log_divergence"].max()),
        }
    print("expert on the WOMD sample (log replay, 80 steps):", report)
    assert report["delta"] == {"overlap_steps": 0, "offroad_steps": 0, "max_divergence_m": pytest.approx(0, abs=1e-3)}
    assert report["bicycle"]["overlap_steps"] == 0 and report["bicycle"]["offroad_steps"] == 0
    assert 0.2 < report["bicycle"]["max_divergence_m"] < 0.6  # SPEC: drifts up to ~0.5 m on real WOMD


def test_batched_rollout_equals_one_scenario_at_a_time(synth_store):
    """Per-scenario termination inside a batch, and padding from other scenarios changes nothing."""
    store = ScenarioStore(synth_store)
    ids = store.ids("train") + []
    batch = store.load("train", ids)
    for agents in ("log", "reactive"):
        cfg = SimConfig(agents=agents)
        together = episode_flags(rollout(Simulator(batch, cfg), ConstantVelocityPlanner()).final)
        assert len(set(together["steps"].tolist())) > 1  # episodes end at different steps
        for i, sid in enumerate(ids):
            alone = episode_flags(rollout(Simulator(store.load("train", [sid]), cfg), ConstantVelocityPlanner()).final)
            for name, value in alone.items():
                assert torch.allclose(value[0].double(), together[name][i].double(), atol=1e-4), (agents, sid, name)


def test_finished_scenarios_stay_frozen_and_reset_mask(synth):
    sim = Simulator(synth, SimConfig(dynamics="delta"))
    state = sim.reset()
    frozen = None
    while not state.done.all():
        before = state
        state, out = sim.step(state, sim.expert_action(state))
        if frozen is None and state.done.any() and not state.done.all():
            frozen = state.done.clone()
        # A scenario that was done before this step is unchanged by it.
        gone = before.done
        assert torch.equal(state.t[gone], before.t[gone]) and torch.equal(state.xyz[gone], before.xyz[gone])
        assert not out.reward[gone].any() and not out.active[gone].any()
    assert frozen is not None
    mask = torch.zeros(synth.batch_size, dtype=torch.bool)
    mask[0] = True
    again = sim.reset(state, mask)
    fresh = sim.reset()
    assert int(again.t[0]) == 10 and torch.equal(again.xyz[0], fresh.xyz[0]) and not again.done[0]
    assert torch.equal(again.t[1:], state.t[1:]) and again.done[1:].all()


_TURNING = FixedActionPlanner((1.0, 0.08), name="turning")  # accelerates and turns left: offroad, into others


@pytest.mark.parametrize("policy", [ConstantVelocityPlanner(), _TURNING])
def test_step_metrics_match_shapely_and_exhaustive_offroad(synth_store, policy):
    sc = _load(synth_store, "train")
    sim = Simulator(sc, SimConfig(end_on_arrival=False))
    r = rollout(sim, policy, record=True)
    tr = r.trace
    edge, prev = road_edge_mask(sc.roadgraph.type, sc.roadgraph.id, sc.roadgraph.valid)
    n_overlap = n_off = 0
    for k in range(r.steps["overlap"].shape[1]):
        xyz, yaw, valid = tr.xyz[:, :, k + 1], tr.yaw[:, :, k + 1], tr.valid[:, :, k + 1]
        corners = box_corners(xyz[..., 0], xyz[..., 1], yaw, sim.length, sim.width)
        for b in range(sc.batch_size):
            s = int(sim.sdc[b])
            ego = shapely.Polygon(corners[b, s].numpy())
            hit = any(
                ego.intersection(shapely.Polygon(corners[b, j].numpy())).area > 1e-6
                for j in range(sim.slots)
                if j != s and valid[b, j]
            )
            assert bool(r.steps["overlap"][b, k]) == hit, (b, k)
            n_overlap += hit
        sdc_corners = corners[sim.bidx, sim.sdc][:, None]
        want = exhaustive_offroad(
            sdc_corners, xyz[sim.bidx, sim.sdc, 2][:, None], sc.roadgraph.xyz, sc.roadgraph.dir, edge, prev
        )
        assert torch.equal(r.steps["offroad"][:, k], want[:, 0])
        n_off += int(want.sum())
    assert n_off > 0 if policy is _TURNING else True
    assert n_overlap + n_off > 0


def _lane_scenario(sdc_speed: float, other=None):
    """A straight 100 m road (edges at y = ±5) with the SDC at 10 m/s along y = 0."""
    tracks = [constant_speed_track(0.0, 0.0, 0.0, 10.0)]
    dims = [(4.5, 2.0)]
    if other is not None:
        tracks.append(other)
        dims.append((4.5, 2.0))
    edges = [edge_line(-20, 150, -5.0, True), edge_line(-20, 150, 5.0, False)]
    return make_scenario(tracks, dims, edges=edges)


def test_reward_terms():
    sim = Simulator(_lane_scenario(10.0), SimConfig(reward=RewardConfig(speed_scale=5.0)))
    state = sim.reset()
    _, out = sim.step(state, torch.tensor([[0.0, 0.0]]))
    assert float(out.reward[0]) == pytest.approx(1.0)  # same speed as the log, nothing flagged
    _, out = sim.step(state, torch.tensor([[-6.0, 0.0]]))  # 0.6 m/s slower: 1 - 0.6/5
    assert float(out.reward[0]) == pytest.approx(1 - 0.6 / 5, abs=1e-5)
    blocker = constant_speed_track(15.0, 0.0, 0.0, 0.0)  # parked ahead: collision from t = 11 on
    sim = Simulator(_lane_scenario(10.0, blocker), SimConfig(end_on_arrival=False))
    r = rollout(sim, ConstantVelocityPlanner())
    hit = r.steps["overlap"][0]
    k = int(hit.nonzero()[0])
    assert float(r.steps["reward"][0, k]) == pytest.approx(1.0 - 1.0, abs=1e-5)
    assert int(r.final.first_collision[0]) == 11 + k and r.final.collision[0]


def test_authors_reward_is_the_raw_speed_divergence_and_the_penalties():
    """`--reward.form authors`: R = −|v_log − v| (m/s) − offroad − overlap − wrong-way per step."""
    authors = RewardConfig(form="authors")
    sim = Simulator(_lane_scenario(10.0), SimConfig(reward=authors))
    state = sim.reset()
    _, out = sim.step(state, torch.tensor([[0.0, 0.0]]))
    assert float(out.reward[0]) == pytest.approx(0.0, abs=1e-6)  # the logged speed, nothing flagged
    _, out = sim.step(state, torch.tensor([[-6.0, 0.0]]))  # a = -6 m/s² for 0.1 s: 0.6 m/s slower
    assert float(out.reward[0]) == pytest.approx(-0.6, abs=1e-5)
    for _ in range(10):  # braking at -6 m/s² for 1 s: 6 m/s slower, past speed_scale (no bound)
        state, out = sim.step(state, torch.tensor([[-6.0, 0.0]]))
    assert float(out.reward[0]) == pytest.approx(-6.0, abs=1e-4)
    blocker = constant_speed_track(15.0, 0.0, 0.0, 0.0)  # parked ahead: an overlap from t = 11 on
    sim = Simulator(_lane_scenario(10.0, blocker), SimConfig(reward=authors, end_on_arrival=False,
                                                             end_on_collision=False))  # fmt: skip
    r = rollout(sim, ConstantVelocityPlanner())  # at the logged speed throughout: R = -overlap
    assert torch.allclose(r.steps["reward"][0], -r.steps["overlap"][0].to(torch.float32), atol=1e-5)
    assert int(r.steps["overlap"][0].sum()) > 1  # the episode went on past the first overlap


def test_carl_reward_pays_route_progress_scaled_by_speed_excess_and_wrong_way():
    """`--reward.form carl`: R = ΔP·f_speed·f_wrong − offroad − overlap. Route: the log at 10 m/s over
    t = 0..90, 90 m; the SDC starts 10 m along it at t = 10; progress is 1 within 3 m of its end."""
    carl = RewardConfig(form="carl", speed_scale=5.0, wrongway_factor=0.5)
    sim = Simulator(_lane_scenario(10.0), SimConfig(reward=carl, end_on_arrival=False))
    r = rollout(sim, ConstantVelocityPlanner())
    per_step = r.steps["reward"][0]
    assert float(per_step[0]) == pytest.approx(1.0 / 90.0, abs=1e-5)  # 1 m of 90 m, at the log's speed
    assert float(per_step.sum()) == pytest.approx(1.0 - 10.0 / 90.0, abs=1e-5)  # the whole route left, once
    assert float(per_step[-1]) == 0.0  # past the route's end: no more progress, nothing for surviving
    state = sim.reset()
    _, out = sim.step(state, torch.tensor([[6.0, 0.0]]))  # 0.6 m/s above the log: f_speed = 1 - 0.6/5
    gain = float(out.log_progress[0] - state.log_progress[0])  # the nearest route point, 1 m on
    assert gain == pytest.approx(1.0 / 90.0, abs=1e-6)
    assert float(out.reward[0]) == pytest.approx(gain * (1 - 0.6 / 5), abs=1e-6)
    for accel in [-6.0] * 16 + [-4.0, 0.0, 0.0]:  # braking to a stop (10 m/s in 1.7 s), then standing still
        state, out = sim.step(state, torch.tensor([[accel, 0.0]]))
    assert float(state.vel[0, 0].norm()) < 1e-4 and float(out.reward[0]) == 0.0  # standing still earns nothing
    state, out = sim.step(state, torch.tensor([[-6.0, 0.0]]))
    assert float(state.vel[0, 0, 0]) < 0 and float(out.reward[0]) == 0.0  # nor does reversing
    no, yes, p0 = torch.tensor([False]), torch.tensor([True]), torch.tensor([0.2])
    facts = StepFacts(speed=torch.tensor([10.0]), log_speed=torch.tensor([10.0]), log_ok=yes, offroad=no,
                      overlap=no, wrong=yes, failed_before=no, progress_before=p0, progress_after=p0 + 0.1)  # fmt: skip
    assert float(carl_reward(carl, facts)[0]) == pytest.approx(0.1 * 0.5, abs=1e-6)  # wrong way: half the increment
    crash = carl_reward(carl, replace(facts, wrong=no, overlap=yes))
    assert float(crash[0]) == pytest.approx(-1.0, abs=1e-6)  # nothing earned at a collision: its penalty only
    blocker = constant_speed_track(15.0, 0.0, 0.0, 0.0)  # parked ahead: the first overlap at t = 11
    sim = Simulator(_lane_scenario(10.0, blocker), SimConfig(reward=carl, end_on_arrival=False, end_on_collision=True))
    r = rollout(sim, ConstantVelocityPlanner())
    k = int(r.steps["overlap"][0].nonzero()[0])
    assert float(r.steps["reward"][0, :k].sum()) == pytest.approx(k / 90.0, abs=1e-5)
    assert float(r.steps["reward"][0, k]) == pytest.approx(-1.0) and int(r.steps["active"][0].sum()) == k + 1
    with pytest.raises(UserError, match=r"--reward\.wrongway-factor"):
        RewardConfig(form="carl", wrongway_factor=2.0)


@pytest.mark.slow  # seconds: left out of the quick tier
def test_progress_reward_sums_to_capped_progress_and_is_forfeited_at_a_collision():
    # Route: the log at 10 m/s over t = 0..90, 90 m; the SDC starts 10 m along it at t = 10.
    reward = RewardConfig(w_speed=0.0, w_progress=2.0, progress_cap=0.95)
    sim = Simulator(_lane_scenario(10.0), SimConfig(reward=reward, end_on_arrival=False))
    r = rollout(sim, ConstantVelocityPlanner())
    per_step = r.steps["reward"][0]
    assert bool((per_step >= 0).all())
    # 0.95 of the route is 85.5 m; the SDC reaches it after 7.55 s, then earns nothing more.
    assert float(per_step.sum()) == pytest.approx(2.0 * (0.95 - 10.0 / 90.0), abs=1e-4)
    assert float(per_step[0]) == pytest.approx(2.0 * 1.0 / 90.0, abs=1e-4)  # 1 m of 90 m in the first step
    assert float(per_step[-1]) == 0.0
    blocker = constant_speed_track(15.0, 0.0, 0.0, 0.0)  # parked ahead: the first overlap at t = 11
    sim = Simulator(_lane_scenario(10.0, blocker), SimConfig(reward=reward, end_on_arrival=False))
    r = rollout(sim, ConstantVelocityPlanner())
    per_step = r.steps["reward"][0]
    k = int(r.steps["overlap"][0].nonzero()[0])
    assert float(per_step[:k].sum()) == pytest.approx(2.0 * k / 90.0, abs=1e-4)
    # w_collision·1 plus the forfeit of P(t−1); afterwards the collision penalty only.
    assert float(per_step[k]) == pytest.approx(-1.0 - 2.0 * (10.0 + k) / 90.0, abs=1e-4)
    assert torch.equal(per_step[k + 1 :], -r.steps["overlap"][0, k + 1 :].to(per_step.dtype))
    keep = Simulator(_lane_scenario(10.0, blocker),
                     SimConfig(reward=replace(reward, progress_forfeit=False), end_on_arrival=False))  # fmt: skip
    assert float(rollout(keep, ConstantVelocityPlanner()).steps["reward"][0, k]) == -1.0
    # levels: 0.2·w_progress per AR[95:75] level passed (P > 0.75 first at 68 m of 90), 2.0 in all.
    levels = Simulator(_lane_scenario(10.0), SimConfig(reward=replace(reward, progress_form="levels"),
                                                       end_on_arrival=False))  # fmt: skip
    per_step = rollout(levels, ConstantVelocityPlanner()).steps["reward"][0]
    assert float(per_step.sum()) == pytest.approx(2.0, abs=1e-5)
    paid = per_step.nonzero()[:, 0]
    assert len(paid) == 5 and int(paid[0]) == 68 - 11 and torch.allclose(per_step[paid], torch.tensor(0.4))


def test_infeasible_jump_and_arrival_step():
    sim = Simulator(_lane_scenario(10.0), SimConfig(dynamics="delta"))
    state = sim.reset()
    _, out = sim.step(state, torch.tensor([[5.0, 0.0, 0.0]]))  # 50 m/s after 10 m/s: |a| = 400 m/s²
    assert out.infeasible[0]
    _, out = sim.step(state, torch.tensor([[1.0, 0.0, 0.0]]))
    assert not out.infeasible[0]
    r = rollout(sim, ExpertPlanner(sim.config.dynamics))
    # Route: 10 m/s from t = 10 to 90 (80 m); PR > 0.9 first when more than 72 m are done, or
    # within 3 m of the end: arrival at t = 10 + 73 = 83 (73 m done, 7 m left).
    assert int(r.final.arrival_step[0]) == 83 and int(r.final.t[0]) == 83 and r.final.done[0]
    assert int(r.final.first_offroad[0]) == NO_STEP


def test_wrong_action_shape_is_rejected(synth):
    sim = Simulator(synth, SimConfig(dynamics="delta"))
    with pytest.raises(ValueError, match="action shape"):
        sim.step(sim.reset(), torch.zeros(synth.batch_size, 2))


def test_progress_is_zero_at_start_and_one_at_the_end_on_the_real_sample(womd):
    sim = Simulator(womd, SimConfig(dynamics="delta", end_on_arrival=False))
    state = sim.reset()
    assert float(state.progress[0]) == 0.0
    r = rollout(sim, ExpertPlanner(sim.config.dynamics), state=state)
    pr = r.steps["progress"][0]
    assert float(pr[-1]) == 1.0 and bool((pr[1:] >= pr[:-1] - 1e-6).all())
    assert np.isclose(rates(episode_flags(r.final))["PR"], 100.0)


def test_log_actions_equal_the_closed_loop_expert_along_the_log(womd):
    from sim.expert import log_actions

    for dynamics in ("delta", "bicycle"):
        actions, ok = log_actions(womd.log, dynamics)
        sim = Simulator(womd, SimConfig(dynamics=dynamics, end_on_arrival=False))
        state = sim.reset()
        s = int(sim.sdc[0])
        # At t = 10 the simulated state is the log, so both experts agree exactly.
        assert torch.equal(sim.expert_action(state)[0], actions[0, s, 10])
        assert ok[0, s, 10:].all()
    delta, ok = log_actions(womd.log, "delta")
    assert (delta[~ok] == 0).all()


def test_fit_objects_keeps_the_sdc_and_its_nearest_objects(synth):
    from sim.batching import fit_objects, tile

    small = fit_objects(synth, 8)
    assert small.log.valid.shape[1] == 8 and (small.objects.sdc_index == 0).all()
    b = torch.arange(synth.batch_size)
    assert torch.equal(small.log.xyz[:, 0], synth.log.xyz[b, synth.objects.sdc_index])
    assert small.objects.is_sdc[:, 0].all() and not small.objects.is_sdc[:, 1:].any()
    big = fit_objects(tile(synth, 7), 200)
    assert big.batch_size == 7 and big.log.valid.shape[1] == 200 and not big.log.valid[:, 128:].any()
    # Cutting only empty slots changes no episode.
    keep = int(synth.log.valid.any(2).sum(1).max())
    same = [
        episode_flags(rollout(Simulator(x), ConstantVelocityPlanner()).final) for x in (synth, fit_objects(synth, keep))
    ]
    for name in ("collision", "offroad", "progress", "steps"):
        assert torch.allclose(same[0][name].double(), same[1][name].double(), atol=1e-5), name


def test_synthetic_roadgraphs_have_no_near_duplicate_points(synth_store):
    """Near-duplicate points (float32 rounding of restored vertices) gave a meaningless `dir`
    that flipped the offroad sign next to them; synth drops points within 1 mm of the previous."""
    for split in ("train", "val"):
        rg = _load(synth_store, split).roadgraph
        step = torch.linalg.vector_norm(rg.xyz[:, 1:, :2] - rg.xyz[:, :-1, :2], dim=-1)
        same = (rg.id[:, 1:] == rg.id[:, :-1]) & rg.valid[:, 1:] & rg.valid[:, :-1]
        assert not ((step < 1e-3) & same).any()
        # Every point but a polyline's last has a unit direction.
        last = torch.ones_like(rg.valid)
        last[:, :-1] = ~same
        norm = torch.linalg.vector_norm(rg.dir[..., :2], dim=-1)
        assert torch.allclose(norm[rg.valid & ~last], torch.ones(()), atol=1e-4)


def test_constant_velocity_under_delta_keeps_the_velocity_vector(synth_store):
    """Delta constant velocity: xy(t) = xy(10) + (t − 10)·v(10)·dt, heading fixed; its first step
    lands where the bicycle's (0, 0) lands (both add v·dt to the position)."""
    sc = _load(synth_store, "val")
    runs = {}
    for dyn in ("bicycle", "delta"):
        sim = Simulator(sc, SimConfig(dynamics=dyn, end_on_arrival=False))
        runs[dyn] = (sim, rollout(sim, ConstantVelocityPlanner(dyn), record=True))
    sim, r = runs["delta"]
    s0 = sim.reset()
    xy0, v0, yaw0 = s0.xyz[sim.bidx, sim.sdc, :2], s0.vel[sim.bidx, sim.sdc], s0.yaw[sim.bidx, sim.sdc]
    for k in (1, 5, 40):
        want = xy0 + k * 0.1 * v0
        assert torch.allclose(r.trace.xyz[sim.bidx, sim.sdc, k, :2], want, atol=2e-3), k
        assert torch.allclose(r.trace.yaw[sim.bidx, sim.sdc, k], yaw0, atol=1e-5)
    bsim, br = runs["bicycle"]
    first = br.trace.xyz[bsim.bidx, bsim.sdc, 1, :2]
    assert torch.allclose(first, r.trace.xyz[sim.bidx, sim.sdc, 1, :2], atol=1e-4)
