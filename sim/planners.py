"""The planner interface and the three reference planners that need no training.

A planner sees the simulator (scenario tensors, configuration) and the current state of a batch
and returns one action per scenario, (B, d) on the state's device, in its own action space
(`dynamics`, a `Dynamics`: bicycle (a, κ) or delta (Δx, Δy, Δyaw)); the simulator must be built
with the same dynamics. Learned planners (model/planner.py) implement the same members and
tokenise the state. `sim.closed_loop.rollout` drives any of them.

- `expert`: inverse dynamics from the simulated SDC state at t to the log at t + 1 (SPEC); with
  delta dynamics it reproduces the log exactly.
- `constant-velocity`: bicycle action (0, 0) at every step; under delta dynamics the same motion
  (the displacement v·dt of the velocity vector in the SDC's frame, no turn), so both dynamics
  move the SDC to the same positions.
- `idm`: the IDM law (SPEC §2) applied to the SDC along its logged route: the SDC's arc length on
  the route (tracked by the simulator) advances by (v + v_new)/2·dt, and the action is the inverse
  dynamics from the current state to the route pose there (heading from the log). Leads are
  found as for IDM agents (look-ahead box, sim/idm.py). Default dynamics: bicycle, which matches
  the route's speed and heading without teleporting; with delta dynamics the planner puts the SDC
  on the route pose itself (a perfect path follower that undoes any Ego-Shift in one step).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Protocol

import torch

from sim.choices import MAX_ACCEL, Dynamics
from sim.dynamics import KinematicState, bicycle_inverse, delta_inverse
from sim.env import SimState, Simulator
from sim.errors import UserError
from sim.idm import (
    IdmParams,
    PathEnd,
    build_paths,
    find_leads,
    idm_acceleration,
    idm_step,
    legacy_params,
    path_pose,
)
from sim.registry import Registry
from sim.scenario import DT


class Planner(Protocol):
    name: str
    dynamics: Dynamics

    def act(self, sim: Simulator, state: SimState) -> torch.Tensor:  # (B, d)
        ...


# The planners `ecd eval --planners NAME` knows by name: NAME -> (its class or factory, called with the
# dynamics; its own dynamics). A new one joins by one module: `@reference_planner("name", Dynamics.X)`
# on its class (tests/test_planners.py adds one). Checkpoints are planners too, by their folder.
REFERENCE_PLANNERS = Registry("planner")  # name -> (factory: Dynamics -> Planner, its own Dynamics)


def reference_planner(name: str, dynamics: Dynamics) -> Callable:
    """Register a planner class (or factory) under `name`, acting by default with `dynamics`."""

    def add(factory):
        REFERENCE_PLANNERS.add(name, (factory, dynamics))
        return factory

    return add


@reference_planner("expert", Dynamics.DELTA)
class ExpertPlanner:
    def __init__(self, dynamics: Dynamics | str = Dynamics.DELTA) -> None:
        self.name, self.dynamics = "expert", Dynamics.parse(dynamics)

    def act(self, sim: Simulator, state: SimState) -> torch.Tensor:
        return sim.expert_action(state)


@reference_planner("constant-velocity", Dynamics.BICYCLE)
class ConstantVelocityPlanner:
    def __init__(self, dynamics: Dynamics | str = Dynamics.BICYCLE) -> None:
        self.name, self.dynamics = "constant-velocity", Dynamics.parse(dynamics)

    def act(self, sim: Simulator, state: SimState) -> torch.Tensor:
        if self.dynamics is Dynamics.BICYCLE:
            return torch.zeros(sim.batch, 2, dtype=state.yaw.dtype, device=state.yaw.device)
        cur = sim.sdc_state(state)  # delta: the velocity's displacement in the SDC frame
        dx, dy = cur.vx * DT, cur.vy * DT
        c, s = torch.cos(cur.yaw), torch.sin(cur.yaw)
        return torch.stack([c * dx + s * dy, -s * dx + c * dy, torch.zeros_like(dx)], dim=-1)


@reference_planner("idm", Dynamics.BICYCLE)
class IdmPlanner:
    """IDM along the SDC's logged route (ecd's IDM conventions). With stop_at_end (the default) the
    route's end is a stop line: a second IDM term with the end as a lead at rest, without time
    headway, 1 m spacing and braking up to the bicycle bound (6 m/s²); the lower acceleration wins.
    The planner then stands at the last logged point instead of driving past it, which only an
    episode that ends at arrival would not notice (docs/evaluation.md: AR[95:75] 74.75 -> 85.0 on
    the default validation split, log replay). Past the end it continues along the last yaw."""

    def __init__(
        self, dynamics: Dynamics | str = Dynamics.BICYCLE, params: IdmParams | None = None, stop_at_end: bool = True
    ) -> None:
        self.name, self.dynamics = "idm", Dynamics.parse(dynamics)
        self.params = params or replace(legacy_params(), path_end=PathEnd.CONTINUE)
        self.stop_at_end = stop_at_end
        self._stop = replace(self.params, time_headway=0.0, min_spacing=1.0, comfort_decel=MAX_ACCEL)
        self._paths: dict[int, object] = {}

    def _route(self, sim: Simulator):
        """The SDC's logged route as a one-object Paths (B, 1, T), cached per simulator."""
        key = id(sim)
        if key not in self._paths:
            self._paths = {key: build_paths(sim.sdc_xy[:, None], sim.sdc_yaw[:, None], sim.sdc_valid[:, None])}
        return self._paths[key]

    def act(self, sim: Simulator, state: SimState) -> torch.Tensor:
        paths = self._route(sim)
        b = sim.bidx
        follower = sim.sdc_onehot
        has, gap, v_lead = find_leads(
            state.xyz[..., :2], state.yaw, state.vel, sim.length, sim.width, state.valid, follower,
            self.params.lookahead,
        )  # fmt: skip
        cur = sim.sdc_state(state)
        v = cur.speed
        pick = lambda t: t[b, sim.sdc][:, None]  # noqa: E731
        s, v = state.route_s[:, None], v[:, None]  # (B, 1)
        has, gap, v_lead = pick(has), pick(gap), pick(v_lead)
        acc = idm_acceleration(v, v_lead, gap, has, self.params)
        if self.stop_at_end:  # the route's end as a stop line: the lower of the two accelerations
            to_end = (paths.length - s).clamp(min=0.0)
            acc = torch.minimum(acc, idm_acceleration(v, torch.zeros_like(v), to_end, torch.ones_like(has), self._stop))
        s_new, v_new = idm_step(s, v, paths, has, gap, v_lead, self.params, acc=acc)
        xy, yaw = path_pose(paths, s_new)  # (B, 1, 2), (B, 1)
        x, y, yaw, v_new = xy[:, 0, 0], xy[:, 0, 1], yaw[:, 0], v_new[:, 0]
        target = KinematicState(x, y, yaw, v_new * torch.cos(yaw), v_new * torch.sin(yaw))
        ok = torch.ones_like(state.done)
        if self.dynamics is Dynamics.BICYCLE:
            return bicycle_inverse(cur, target, ok, ok)
        return delta_inverse(cur, target, ok, ok)


def make_planner(name: str, dynamics: Dynamics | str | None = None) -> Planner:
    """A reference planner by name; dynamics defaults to the planner's own (expert: delta)."""
    if name not in REFERENCE_PLANNERS:
        raise UserError(f"unknown planner {name!r}; expected one of {', '.join(REFERENCE_PLANNERS)} (or a checkpoint)")
    factory, own = REFERENCE_PLANNERS[name]
    return factory(Dynamics.parse(dynamics) if dynamics else own)
