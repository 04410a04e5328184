"""The batched closed-loop simulator (SPEC §2): reset, step, expert actions.

One `Simulator` wraps a batch of scenarios (B scenarios x A object slots, from the store's loader)
and its static, precomputed context: the SDC's route, road-edge points, IDM paths and which
objects IDM controls. `SimState` is a frozen tree of batched tensors holding only the *current*
step (O(B·A) per step, never the whole (B, A, T) trajectory) plus per-episode accumulators, so
`step` is a pure function: state, action -> new state, per-step outputs. Every scenario has its
own clock `t`; a finished scenario (arrival or t = 90) is frozen while the others go on, and
`reset(state, mask)` restarts only the masked scenarios (PPO's per-scenario resets).

Per step, for the SDC: overlap with every valid object (SAT), offroad (cached road-edge points,
exact by certificate, sim/edges.py), kinematic infeasibility, log divergence, wrong-way, progress
on the logged route, arrival and the reward. Metrics are evaluated on the state after each
action, i.e. at t = 11..90 (the initial state is the log, or a validated Ego-Shift of it).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import torch

from sim.config import SimConfig
from sim.dynamics import KinematicState, bicycle_forward, bicycle_inverse, delta_forward, delta_inverse
from sim.edges import EdgeCache, RoadEdges, build_cache, cached_signed_distance
from sim.idm import (
    GapModel,
    LeadSpeed,
    PathEnd,
    PathFollowing,
    Paths,
    build_paths,
    control_set,
    find_leads,
    find_leads_boxes,
    idm_acceleration,
    idm_step,
    last_valid_step,
    path_pose,
    tangent_follow,
)  # fmt: skip
from sim.metrics import kinematic_infeasibility, log_divergence, wrong_way
from sim.offroad import Z_WEIGHT
from sim.overlap import box_corners, boxes_overlap
from sim.protocol import EPISODE_METRICS, EpisodeMetric, Fold
from sim.reward_terms import StepFacts, check_terms, step_reward
from sim.route_progress import build_route, log_progress, progress_ratio, project
from sim.scenario import DT, Scenario, _TensorTree
from sim.shift import apply_shift, candidate_shifts
from sim.tree import tree_map

NO_STEP = -1  # "never" in step-index fields


@dataclass(frozen=True)
class SimState(_TensorTree):
    """Current step of B scenarios and their episode so far."""

    t: torch.Tensor  # (B,) int64 current step
    xyz: torch.Tensor  # (B, A, 3) box centres [m]
    yaw: torch.Tensor  # (B, A) [rad]
    vel: torch.Tensor  # (B, A, 2) [m/s]
    valid: torch.Tensor  # (B, A) bool
    idm_s: torch.Tensor  # (B, A) arc length along the own logged path (IDM objects) [m]
    idm_v: torch.Tensor  # (B, A) IDM speed [m/s]
    route_s: torch.Tensor  # (B,) SDC's arc length on its route [m]
    route_s0: torch.Tensor  # (B,) the same at the first step [m]
    progress: torch.Tensor  # (B,) progress ratio in [0, 1] on the route (end-at-arrival protocol)
    log_progress: torch.Tensor  # (B,) full-episode protocol progress in [0, 1] (sim/route_progress.py)
    log_progress_max: torch.Tensor  # (B,) its maximum over the steps taken (0 before the first)
    done: torch.Tensor  # (B,) bool, the episode has ended
    arrived: torch.Tensor  # (B,) bool
    offroad: torch.Tensor  # (B,) bool, offroad at some step so far
    collision: torch.Tensor  # (B,) bool, overlap at some step so far
    wrong_way: torch.Tensor  # (B,) bool, wrong-way at some step so far
    infeasible: torch.Tensor  # (B,) bool, kinematically infeasible at some step so far
    arrival_step: torch.Tensor  # (B,) int64, t of arrival or NO_STEP
    first_offroad: torch.Tensor  # (B,) int64
    first_collision: torch.Tensor  # (B,) int64
    steps: torch.Tensor  # (B,) int64, controlled steps taken
    log_div_sum: torch.Tensor  # (B,) sum of per-step log divergence [m]
    reward_sum: torch.Tensor  # (B,)
    shift: torch.Tensor  # (B, 3) applied Ego-Shift (Δx, Δy [m, SDC frame], Δyaw [rad])
    shift_draw: torch.Tensor  # (B,) int64, accepted draw index, NO_STEP if unshifted
    edges: EdgeCache  # road-edge points near the SDC
    metric_acc: torch.Tensor  # (B, M) the registered episode metrics' accumulators (sim/protocol.py)


@dataclass(frozen=True)
class StepOutput(_TensorTree):
    """Per-step SDC metrics after an action, each (B,); zeros where `active` is False."""

    active: torch.Tensor  # bool: the scenario took this step
    t: torch.Tensor  # int64: the step the metrics describe
    overlap: torch.Tensor  # bool
    offroad: torch.Tensor  # bool
    infeasible: torch.Tensor  # bool
    wrong_way: torch.Tensor  # bool
    log_divergence: torch.Tensor  # m
    progress: torch.Tensor
    log_progress: torch.Tensor
    reward: torch.Tensor
    done: torch.Tensor  # bool: the episode is over after this step
    ended: torch.Tensor  # bool: it ended at this step


def tree_where(mask: torch.Tensor, a, b):
    """Field-wise torch.where(mask, a, b) for two trees whose tensors lead with (B, ...)."""
    return tree_map(lambda va, vb: torch.where(mask.view(-1, *([1] * (va.dim() - 1))), va, vb), a, b)


@dataclass(frozen=True)
class Followers(_TensorTree):
    """The objects IDM may drive (`idm_mask`) compacted to the front of their own axis F, with
    their logged trajectories (Waymax's path following reads whole rows every step): gathered
    once per simulator instead of at every step. Padding entries have slot A (past the last)."""

    slot: torch.Tensor  # (B, F) long: the object slot; A for padding
    log_xy: torch.Tensor  # (B, F, T, 2)
    log_yaw: torch.Tensor  # (B, F, T)
    log_valid: torch.Tensor  # (B, F, T) bool
    log_last: torch.Tensor  # (B, F) long: the last valid logged step

    @classmethod
    def of(cls, idm_mask: torch.Tensor, log) -> Followers:
        b, a = idm_mask.shape
        nf = max(int(idm_mask.sum(1).max()) if b else 0, 1)
        order = torch.argsort((~idm_mask).to(torch.int8), dim=1, stable=True)[:, :nf]  # (B, F)
        rows = torch.arange(b, device=idm_mask.device)[:, None]
        valid = log.valid[rows, order]
        return cls(
            slot=torch.where(torch.gather(idm_mask, 1, order), order, a),
            log_xy=log.xyz[rows, order, :, :2].contiguous(), log_yaw=log.yaw[rows, order],
            log_valid=valid, log_last=last_valid_step(valid),
        )  # fmt: skip

    def gather(self, t: torch.Tensor) -> torch.Tensor:
        """(B, F, ...) rows of a per-object tensor t (B, A, ...) (padding: the last object's)."""
        idx = self.slot.clamp(max=t.shape[1] - 1)
        return torch.gather(t, 1, idx.view(*idx.shape, *[1] * (t.dim() - 2)).expand(-1, -1, *t.shape[2:]))

    def scatter(self, t: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
        """t (B, A, ...) with the followers' rows replaced by new (B, F, ...)."""
        grown = torch.cat([t, t[:, :1]], dim=1)  # (B, A + 1, ...): padding writes to the spare row
        idx = self.slot.view(*self.slot.shape, *[1] * (t.dim() - 2)).expand(-1, -1, *t.shape[2:])
        return grown.scatter(1, idx, new)[:, : t.shape[1]]


def _max_progress(state: SimState, log_prog: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(P(t−1), P(t)), each (B,): the maximum full-episode progress before and after this step
    (log_prog: the progress now), what the progress rewards pay the gain of."""
    before = torch.maximum(state.log_progress_max, state.log_progress)
    return before, torch.maximum(before, log_prog)


def fold_metrics(registered: tuple[EpisodeMetric, ...], acc: torch.Tensor, facts: StepFacts) -> torch.Tensor:
    """(B, M) the registered metrics' accumulators after one more step (sim/protocol.py Fold)."""
    if not registered:
        return acc
    columns = []
    for k, m in enumerate(registered):
        value, before = m.value(facts).to(acc.dtype), acc[:, k]
        columns.append(torch.maximum(before, value) if m.fold in (Fold.ANY, Fold.MAX) else before + value)
    return torch.stack(columns, 1)


class Simulator:
    """Closed-loop simulation of a batch of scenarios under one configuration."""

    def __init__(self, scenario: Scenario, config: SimConfig | None = None) -> None:
        self.scenario = scenario
        self.config = cfg = config or SimConfig()
        check_terms(cfg.reward)
        self.episode_metrics = tuple(EPISODE_METRICS.values())  # the registered metrics this simulator keeps
        log = scenario.log
        device = scenario.device
        b, a, t = log.valid.shape
        if not cfg.last_step < t:
            raise ValueError(f"last_step {cfg.last_step} needs {cfg.last_step + 1} logged steps, scenarios have {t}")
        self.batch, self.slots = b, a
        self.bidx = torch.arange(b, device=device)
        self.sdc = scenario.objects.sdc_index  # (B,)
        self.sdc_onehot = torch.nn.functional.one_hot(self.sdc, a).bool()  # (B, A)
        self.length, self.width = log.dims[..., 0], log.dims[..., 1]  # (B, A)
        # The SDC's log (B, T, ...) and its route.
        self.sdc_xy = log.xyz[self.bidx, self.sdc, :, :2]
        self.sdc_yaw = log.yaw[self.bidx, self.sdc]
        self.sdc_valid = log.valid[self.bidx, self.sdc]
        self.sdc_speed = log.speed[self.bidx, self.sdc]
        self.route = build_route(self.sdc_xy, self.sdc_valid)
        self.road_edges = RoadEdges.from_roadgraph(scenario.roadgraph)
        # IDM: which objects it drives (sim/idm.py `control_set`).
        t0 = cfg.first_step
        if cfg.agents == "reactive":
            self.paths = build_paths(log.xyz[..., :2], log.yaw, log.valid)
            self.idm_mask = control_set(
                log.xyz[:, :, 0, :2], log.yaw[:, :, 0], self.length, self.width, log.valid[:, :, 0],
                log.valid[:, :, t0], self.sdc_onehot, cfg.idm.control_set,
            )  # fmt: skip
        else:
            self.paths = None
            self.idm_mask = torch.zeros(b, a, dtype=torch.bool, device=device)
        tangent = cfg.agents == "reactive" and cfg.idm.path_following is PathFollowing.TANGENT
        self.follow = Followers.of(self.idm_mask, log) if tangent else None  # Waymax's path following

    @cached_property
    def sdc_paths(self) -> Paths:
        """The SDC's logged path as a one-object Paths (B, 1, T) (sim/idm.py): path tokens
        (model/tokens.py) and the corrective tracker (sim/tracker.py) read it. Made once per
        simulator; ScenarioBank makes it up front, so that reloaded slots (`assign`) get theirs."""
        return build_paths(self.sdc_xy[:, None], self.sdc_yaw[:, None], self.sdc_valid[:, None])

    # ------------------------------------------------------------------ helpers

    def _log_at(self, t: torch.Tensor):
        """Logged (xyz (B, A, 3), yaw, vel (B, A, 2), valid) at per-scenario steps t (B,)."""
        log = self.scenario.log
        return log.xyz[self.bidx, :, t], log.yaw[self.bidx, :, t], log.vel[self.bidx, :, t], log.valid[self.bidx, :, t]

    def sdc_state(self, state: SimState) -> KinematicState:
        """The SDC's current kinematic state, tensors (B,)."""
        xyz, yaw, vel = state.xyz[self.bidx, self.sdc], state.yaw[self.bidx, self.sdc], state.vel[self.bidx, self.sdc]
        return KinematicState(xyz[:, 0], xyz[:, 1], yaw, vel[:, 0], vel[:, 1])

    def _sdc_corners(self, x, y, yaw) -> torch.Tensor:
        """(..., 4, 2) corners of SDC boxes at poses of leading shape (B, ...)."""
        extra = x.dim() - 1
        length = self.length[self.bidx, self.sdc].view(-1, *([1] * extra)).expand_as(x)
        width = self.width[self.bidx, self.sdc].view(-1, *([1] * extra)).expand_as(x)
        return box_corners(x, y, yaw, length, width)

    def _collides(self, sdc_corners: torch.Tensor, xyz, yaw, valid) -> torch.Tensor:
        """(B, N) bool: SDC boxes (B, N, 4, 2) overlap any valid non-SDC object (B, A)."""
        others = box_corners(xyz[..., 0], xyz[..., 1], yaw, self.length, self.width)  # (B, A, 4, 2)
        n, a = sdc_corners.shape[1], others.shape[1]
        hit = boxes_overlap(
            sdc_corners[:, :, None].expand(-1, -1, a, -1, -1), others[:, None].expand(-1, n, -1, -1, -1)
        )
        return (hit & (valid & ~self.sdc_onehot)[:, None, :]).any(-1)

    def _offroad(self, corners: torch.Tensor, z: torch.Tensor, edges: EdgeCache, centre: torch.Tensor):
        """(B, N) bool for SDC corners (B, N, 4, 2) at height z (B,), and the updated cache."""
        b, n = corners.shape[:2]
        query = torch.cat([corners, z.view(b, 1, 1, 1).expand(b, n, 4, 1)], dim=-1).reshape(b, n * 4, 3)
        sd, edges = cached_signed_distance(edges, self.road_edges, query, centre, self.config.edge_cache_size, Z_WEIGHT)
        return (sd.view(b, n, 4) > 0).any(-1), edges

    # ------------------------------------------------------------------ reset

    def reset(self, state: SimState | None = None, mask: torch.Tensor | None = None) -> SimState:
        """Initial state (log copied up to first_step, Ego-Shift applied); with `state` and
        `mask` (B,) bool, only the masked scenarios restart and the others keep their state."""
        cfg = self.config
        device = self.scenario.device
        t = torch.full((self.batch,), cfg.first_step, dtype=torch.long, device=device)
        xyz, yaw, vel, valid = self._log_at(t)
        sdc_xyz = xyz[self.bidx, self.sdc]  # (B, 3)
        edges = build_cache(self.road_edges, sdc_xyz, cfg.edge_cache_size, Z_WEIGHT)
        shift, draw, edges = self._draw_shift(xyz, yaw, vel, valid, edges)
        x, y, syaw, vx, vy = apply_shift(
            sdc_xyz[:, 0],
            sdc_xyz[:, 1],
            yaw[self.bidx, self.sdc],
            vel[self.bidx, self.sdc, 0],
            vel[self.bidx, self.sdc, 1],
            shift,
        )
        onehot = self.sdc_onehot
        xyz = torch.where(onehot[..., None], torch.stack([x, y, sdc_xyz[:, 2]], -1)[:, None], xyz)
        yaw = torch.where(onehot, syaw[:, None], yaw)
        vel = torch.where(onehot[..., None], torch.stack([vx, vy], -1)[:, None], vel)
        valid = valid | onehot
        s_prev = self.route.time_arc[:, cfg.first_step]
        route_s = project(self.route, torch.stack([x, y], -1), s_prev)
        if self.paths is not None:
            idm_s = self.paths.time_arc[:, :, cfg.first_step]
            idm_v = torch.linalg.vector_norm(vel, dim=-1)
        else:
            idm_s = idm_v = torch.zeros_like(yaw)
        false = torch.zeros(self.batch, dtype=torch.bool, device=device)
        never = torch.full((self.batch,), NO_STEP, dtype=torch.long, device=device)
        zero = torch.zeros(self.batch, dtype=yaw.dtype, device=device)
        fresh = SimState(
            t=t, xyz=xyz, yaw=yaw, vel=vel, valid=valid, idm_s=idm_s, idm_v=idm_v,
            route_s=route_s, route_s0=route_s,
            progress=progress_ratio(self.route, torch.stack([x, y], -1), route_s, route_s),
            log_progress=log_progress(self.route, torch.stack([x, y], -1)), log_progress_max=zero,
            done=false, arrived=false, offroad=false, collision=false, wrong_way=false, infeasible=false,
            arrival_step=never, first_offroad=never, first_collision=never,
            steps=torch.zeros_like(t), log_div_sum=zero, reward_sum=zero, shift=shift, shift_draw=draw, edges=edges,
            metric_acc=torch.zeros(self.batch, len(self.episode_metrics), dtype=yaw.dtype, device=device),
        )  # fmt: skip
        if state is None or mask is None:
            return fresh
        return tree_where(mask, fresh, state)

    def _draw_shift(self, xyz, yaw, vel, valid, edges: EdgeCache):
        """(shift (B, 3), accepted draw (B,), cache): the first valid candidate per scenario."""
        cfg = self.config.shift
        cand = candidate_shifts(cfg, self.scenario.scenario_id, xyz.device).to(yaw.dtype)  # (B, N, 3)
        if not cfg.active:
            return cand[:, 0], torch.full((self.batch,), NO_STEP, dtype=torch.long, device=xyz.device), edges
        n = cand.shape[1]
        sdc_xyz, sdc_yaw, sdc_vel = xyz[self.bidx, self.sdc], yaw[self.bidx, self.sdc], vel[self.bidx, self.sdc]
        rep = lambda v: v[:, None].expand(-1, n)  # noqa: E731
        x, y, syaw, _, _ = apply_shift(
            rep(sdc_xyz[:, 0]), rep(sdc_xyz[:, 1]), rep(sdc_yaw), rep(sdc_vel[:, 0]), rep(sdc_vel[:, 1]), cand
        )
        corners = self._sdc_corners(x, y, syaw)  # (B, N, 4, 2)
        bad = self._collides(corners, xyz, yaw, valid)
        off, edges = self._offroad(corners, sdc_xyz[:, 2], edges, sdc_xyz)
        ok = ~(bad | off)  # (B, N)
        first = torch.argmax(ok.to(torch.int8), dim=1)
        any_ok = ok.any(dim=1)
        shift = torch.where(any_ok[:, None], cand[self.bidx, first], torch.zeros_like(cand[:, 0]))
        draw = torch.where(any_ok, first, torch.full_like(first, NO_STEP))
        return shift, draw, edges

    # ------------------------------------------------------------------ step

    def step(self, state: SimState, action: torch.Tensor) -> tuple[SimState, StepOutput]:
        """Advance every unfinished scenario by one step; action (B, 2) bicycle or (B, 3) delta."""
        cfg = self.config
        if action.shape != (self.batch, cfg.action_dim):
            raise ValueError(
                f"action shape {tuple(action.shape)} != ({self.batch}, {cfg.action_dim}) for {cfg.dynamics}"
            )
        active = ~state.done
        t_next = torch.clamp(state.t + 1, max=cfg.last_step)
        xyz, yaw, vel, valid = self._log_at(t_next)  # log replay for everyone first
        if self.paths is not None:
            xyz, yaw, vel, valid, idm_s, idm_v = self._idm(state, xyz, yaw, vel, valid, t_next)
        else:
            idm_s, idm_v = state.idm_s, state.idm_v
        # The SDC follows the action; it stays valid and keeps its z.
        cur = self.sdc_state(state)
        nxt = (bicycle_forward if cfg.dynamics == "bicycle" else delta_forward)(cur, action.to(cur.x.dtype))
        onehot = self.sdc_onehot
        sdc_z = state.xyz[self.bidx, self.sdc, 2]
        xyz = torch.where(onehot[..., None], torch.stack([nxt.x, nxt.y, sdc_z], -1)[:, None], xyz)
        yaw = torch.where(onehot, nxt.yaw[:, None], yaw)
        vel = torch.where(onehot[..., None], torch.stack([nxt.vx, nxt.vy], -1)[:, None], vel)
        valid = valid | onehot

        # SDC metrics at t_next.
        sdc_xy = torch.stack([nxt.x, nxt.y], -1)
        corners = self._sdc_corners(nxt.x[:, None], nxt.y[:, None], nxt.yaw[:, None])  # (B, 1, 4, 2)
        overlap = self._collides(corners, xyz, yaw, valid)[:, 0]
        offroad, edges = self._offroad(corners, sdc_z, state.edges, torch.stack([nxt.x, nxt.y, sdc_z], -1))
        offroad = offroad[:, 0]
        true = torch.ones_like(active)
        infeasible = kinematic_infeasibility(cur, nxt, true, true)
        log_xy = self.sdc_xy[self.bidx, t_next]
        log_ok = self.sdc_valid[self.bidx, t_next]
        divergence = torch.where(log_ok, log_divergence(sdc_xy, log_xy), torch.zeros_like(nxt.x))
        wrong = wrong_way(sdc_xy, nxt.yaw, self.sdc_xy, self.sdc_yaw, self.sdc_valid)
        route_s = project(self.route, sdc_xy, state.route_s)
        progress = progress_ratio(self.route, sdc_xy, route_s, state.route_s0)
        log_prog = log_progress(self.route, sdc_xy)
        collision_any = state.collision | overlap
        offroad_any = state.offroad | offroad
        before, after = _max_progress(state, log_prog)
        facts = StepFacts(
            speed=nxt.speed, log_speed=self.sdc_speed[self.bidx, t_next], log_ok=log_ok, offroad=offroad,
            overlap=overlap, wrong=wrong, failed_before=state.offroad | state.collision, progress_before=before,
            progress_after=after,
        )  # fmt: skip
        reward = step_reward(cfg.reward, facts)
        arrived = state.arrived | ((progress > cfg.arrival_progress) & ~collision_any & ~offroad_any)
        done = t_next >= cfg.last_step
        if cfg.end_on_arrival:
            done = done | arrived
        if cfg.end_on_collision:
            done = done | collision_any
        if cfg.end_on_offroad:
            done = done | offroad_any
        first = lambda prev, now: torch.where((prev == NO_STEP) & now, t_next, prev)  # noqa: E731
        new = SimState(
            t=t_next, xyz=xyz, yaw=yaw, vel=vel, valid=valid, idm_s=idm_s, idm_v=idm_v,
            route_s=route_s, route_s0=state.route_s0, progress=progress, log_progress=log_prog,
            log_progress_max=torch.maximum(state.log_progress_max, log_prog), done=done, arrived=arrived,
            offroad=offroad_any, collision=collision_any, wrong_way=state.wrong_way | wrong,
            infeasible=state.infeasible | infeasible,
            arrival_step=first(state.arrival_step, arrived), first_offroad=first(state.first_offroad, offroad),
            first_collision=first(state.first_collision, overlap), steps=state.steps + 1,
            log_div_sum=state.log_div_sum + divergence, reward_sum=state.reward_sum + reward,
            shift=state.shift, shift_draw=state.shift_draw, edges=edges,
            metric_acc=fold_metrics(self.episode_metrics, state.metric_acc, facts),
        )  # fmt: skip
        new = replace(tree_where(active, new, state), edges=edges)  # finished scenarios stay frozen
        gate = lambda v: torch.where(active, v, torch.zeros_like(v))  # noqa: E731
        out = StepOutput(
            active=active, t=t_next, overlap=gate(overlap), offroad=gate(offroad), infeasible=gate(infeasible),
            wrong_way=gate(wrong), log_divergence=gate(divergence), progress=new.progress,
            log_progress=new.log_progress, reward=gate(reward),
            done=new.done, ended=active & done,
        )  # fmt: skip
        return new, out

    def _idm(self, state: SimState, xyz, yaw, vel, valid, t_next):
        """IDM objects valid now follow their paths (and stay valid); the others keep the logged
        values given, so an IDM object that appears in the log later is injected from it."""
        p = self.config.idm
        ctrl = self.idm_mask & state.valid  # (B, A) driven this step
        cur_xy = state.xyz[..., :2]
        if p.gap_model is GapModel.BOXES:
            has, gap, v_lead, lead = find_leads_boxes(cur_xy, state.yaw, state.vel, self.length, self.width,
                                                      state.valid, ctrl, p.lookahead)  # fmt: skip
            if p.lead_speed is LeadSpeed.PROJECTED:
                lv = torch.gather(state.vel, 1, lead.clamp(min=0)[..., None].expand(-1, -1, 2))
                v_lead = torch.where(has, (lv * torch.stack([torch.cos(state.yaw), torch.sin(state.yaw)], -1)).sum(-1),
                                     v_lead)  # fmt: skip
        else:
            has, gap, v_lead = find_leads(cur_xy, state.yaw, state.vel, self.length, self.width, state.valid, ctrl,
                                          p.lookahead, scalar_speed=p.lead_speed is LeadSpeed.SCALAR)  # fmt: skip
        log = self.scenario.log
        if p.path_following is PathFollowing.TANGENT:
            v = torch.linalg.vector_norm(state.vel, dim=-1)
            v_idm = torch.clamp(v + idm_acceleration(v, v_lead, gap, has, p) * DT, min=0.0)
            f = self.follow  # every object IDM may drive, (B, F): the controlled ones among them
            nxy, nyaw, nvel = tangent_follow(f.gather(cur_xy), f.gather(state.yaw), f.gather(state.vel),
                                             f.gather(v_idm), f.log_xy, f.log_yaw, f.log_valid, f.log_last)  # fmt: skip
            pxy, pyaw, pvel = f.scatter(cur_xy, nxy), f.scatter(state.yaw, nyaw), f.scatter(state.vel, nvel)
            s_new, v_new, stays = state.idm_s, torch.linalg.vector_norm(pvel, dim=-1), ctrl
        else:
            s_new, v_new = idm_step(state.idm_s, state.idm_v, self.paths, has, gap, v_lead, p)
            pxy, pyaw = path_pose(self.paths, s_new)
            pvel = v_new[..., None] * torch.stack([torch.cos(pyaw), torch.sin(pyaw)], -1)
            stays = ctrl & ~((s_new > self.paths.length) & (p.path_end is PathEnd.LEAVE))
        xyz = torch.where(ctrl[..., None], torch.cat([pxy, state.xyz[..., 2:]], -1), xyz)
        yaw = torch.where(ctrl, pyaw, yaw)
        vel = torch.where(ctrl[..., None], pvel, vel)
        valid = torch.where(ctrl, stays, valid)
        # Injected (IDM objects invalid now, valid in the log next): their path state starts from the log.
        injected = self.idm_mask & ~state.valid & valid
        s_log = self.paths.time_arc[self.bidx, :, t_next]
        v_log = torch.linalg.vector_norm(log.vel[self.bidx, :, t_next], dim=-1)
        idm_s = torch.where(ctrl, s_new, torch.where(injected, s_log, state.idm_s))
        idm_v = torch.where(ctrl, v_new, torch.where(injected, v_log, state.idm_v))
        return xyz, yaw, vel, valid, idm_s, idm_v

    # ------------------------------------------------------------------ expert

    def expert_action(self, state: SimState) -> torch.Tensor:
        """(B, action_dim): inverse dynamics from the SDC's simulated state at t to the log at t+1."""
        t_next = torch.clamp(state.t + 1, max=self.config.last_step)
        cur = self.sdc_state(state)
        log = self.scenario.log
        nxyz, nvel = log.xyz[self.bidx, self.sdc, t_next], log.vel[self.bidx, self.sdc, t_next]
        nxt = KinematicState(nxyz[:, 0], nxyz[:, 1], log.yaw[self.bidx, self.sdc, t_next], nvel[:, 0], nvel[:, 1])
        ok = torch.ones_like(state.done)
        nxt_ok = self.sdc_valid[self.bidx, t_next]
        if self.config.dynamics == "bicycle":
            return bicycle_inverse(cur, nxt, ok, nxt_ok)
        return delta_inverse(cur, nxt, ok, nxt_ok)
