"""A corrective path tracker on the SDC's logged path: the oracle that labels states off the log.

The expert (`Simulator.expert_action`) is the one-step inverse from the simulated state at t to
the log at t + 1: it restores the logged heading and speed, but not the position, so a state
beside the log keeps its lateral error for ever. The tracker returns to the path. From the SDC's
arc length s on its logged route (`SimState.route_s`) and its signed lateral error e (left of the
path positive) and with the look-ahead distance L = max(v·horizon, min_distance):

    speed target     v* = v_log(t + 1) + speed_gain · (s_log(t) − s)
    the step's arc   Δs = (v + v*)/2 · dt
    heading target   ψ* = yaw_path(s + Δs) − atan(e / L)
    position target  p* = path(s + Δs) + n(s + Δs) · e · max(0, 1 − Δs / L)

With stop_decel = b > 0, once the SDC is within stop_margin of its route's end or past it (along
the route's last heading), the speed target is max(0, v − b·dt): it brakes to a stand there
instead of driving on. Only an SDC ahead of its log's clock gets there before the episode ends
(the log itself reaches its end at the last step), so the rule never contradicts the log's own
labels; `lead` (steps) runs the log's clock ahead for the speed target, so that a replay
reaches the end early and shows such states. With stop_ahead as well, the speed target is capped
before the end by sqrt(2·b·max(0, d − stop_margin)), d the path left: it brakes at b so as to
stand at the end, rather than from the end on (v²/2b further, which in a curve is off the road).
That cap can also slow a replay on the log's clock in its last steps, where the log drives on.

The action is the dynamics inverse from the current state to (p*, ψ*, v*) (the same
`bicycle_inverse` / `delta_inverse` the expert uses), clipped to the action range. The lateral
error then decays as de/ds = −e/L: by e^-1 over one look-ahead distance of travel, without
overshoot. On the log itself (e = 0, s = s_log(t)) the targets are the path's pose one step of
travel ahead and the log's next speed, i.e. the logged next state up to the interpolation of the
path between logged points (tests/test_tracker.py).

`TrackerPlanner` drives the tracker as a planner; `pipeline/tokens/shards.py` uses
`tracker_target` to label the states of perturbed replays (corrective labels, docs/model.md).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from sim.choices import Dynamics
from sim.dynamics import KinematicState, bicycle_inverse, delta_inverse, wrap_angle
from sim.env import SimState, Simulator
from sim.idm import path_pose
from sim.scenario import DT


@dataclass(frozen=True)
class TrackerGains:
    horizon: float = 1.0  # s: the look-ahead distance is v·horizon ...
    min_distance: float = 3.0  # m: ... but at least this
    speed_gain: float = 0.5  # 1/s: speed added per metre of lag behind the log's clock
    stop_decel: float = 0.0  # m/s²: > 0 brakes to a stand at the route's end; 0 drives on past it
    stop_margin: float = 1.0  # m: braking starts this far before the end
    stop_ahead: bool = False  # with stop_decel: brake before the end so as to stand there

    def to_dict(self) -> dict:
        return asdict(self)


def lateral_error(sim: Simulator, state: SimState) -> tuple[torch.Tensor, torch.Tensor]:
    """(e (B,), heading error (B,)): the SDC's signed distance left of its logged path at its arc
    length s [m], and its yaw minus the path's there [rad]."""
    cur = sim.sdc_state(state)
    xy, yaw = path_pose(sim.sdc_paths, state.route_s[:, None])
    xy, yaw = xy[:, 0], yaw[:, 0]
    e = -torch.sin(yaw) * (cur.x - xy[:, 0]) + torch.cos(yaw) * (cur.y - xy[:, 1])
    return e, wrap_angle(cur.yaw - yaw)


def past_end(sim: Simulator, state: SimState) -> torch.Tensor:
    """(B,) how far the SDC is past its route's end along the route's last heading [m] (0 before it)."""
    paths = sim.sdc_paths
    end_xy, end_yaw = path_pose(paths, paths.length)
    cur = sim.sdc_state(state)
    ahead = torch.cos(end_yaw[:, 0]) * (cur.x - end_xy[:, 0, 0]) + torch.sin(end_yaw[:, 0]) * (cur.y - end_xy[:, 0, 1])
    at_end = state.route_s >= sim.route.length - 1e-3
    return torch.where(at_end, ahead.clamp(min=0.0), torch.zeros_like(ahead))


@dataclass(frozen=True)
class TrackerTarget:
    """One step of the tracker: where it sends the SDC, before any action space."""

    current: KinematicState  # the SDC now
    target: KinematicState  # (p*, ψ*, v*) one step on (module docstring)
    lateral_error: torch.Tensor  # (B,) e [m], left of the path positive

    def action(self, dynamics: Dynamics | str) -> torch.Tensor:
        """(B, d) the dynamics inverse from the current state to the target, clipped to the action range."""
        ok = torch.ones_like(self.lateral_error, dtype=torch.bool)
        inverse = bicycle_inverse if Dynamics.parse(dynamics) is Dynamics.BICYCLE else delta_inverse
        return inverse(self.current, self.target, ok, ok)


def tracker_target(
    sim: Simulator, state: SimState, gains: TrackerGains = TrackerGains(), lead: torch.Tensor | None = None
) -> TrackerTarget:
    """The tracker's target from the simulated state (module docstring); lead (B,) steps the speed
    target's clock runs ahead of the simulation's (None: 0)."""
    cur = sim.sdc_state(state)
    v = cur.speed
    e, _ = lateral_error(sim, state)
    last = sim.config.last_step
    clock = state.t if lead is None else torch.clamp(state.t + lead, max=last)
    lag = sim.route.time_arc[sim.bidx, clock] - state.route_s  # m behind the log's clock
    v_target = torch.clamp(sim.sdc_speed[sim.bidx, torch.clamp(clock + 1, max=last)] + gains.speed_gain * lag, min=0.0)
    if gains.stop_decel > 0:
        left = sim.route.length - state.route_s - past_end(sim, state)  # (B,) path left [m], < 0 past the end
        if gains.stop_ahead:
            room = (left - gains.stop_margin).clamp(min=0.0)
            v_target = torch.minimum(v_target, torch.sqrt(2 * gains.stop_decel * room))
        at_end = left <= gains.stop_margin
        v_target = torch.where(at_end, torch.clamp(v - gains.stop_decel * DT, min=0.0), v_target)
    reach = torch.clamp(v * gains.horizon, min=gains.min_distance)  # L (B,)
    step = 0.5 * (v + v_target) * DT  # the arc of this step [m]
    xy, yaw_path = path_pose(sim.sdc_paths, (state.route_s + step)[:, None])
    xy, yaw_path = xy[:, 0], yaw_path[:, 0]
    heading = wrap_angle(yaw_path - torch.atan(e / reach))
    keep = torch.clamp(1.0 - step / reach, min=0.0) * e  # the lateral error left after one step
    px, py = xy[:, 0] - torch.sin(yaw_path) * keep, xy[:, 1] + torch.cos(yaw_path) * keep
    target = KinematicState(px, py, heading, v_target * torch.cos(heading), v_target * torch.sin(heading))
    return TrackerTarget(cur, target, e)


def tracker_action(
    sim: Simulator, state: SimState, dynamics: Dynamics | str, gains: TrackerGains = TrackerGains(),
    lead: torch.Tensor | None = None,
) -> torch.Tensor:  # fmt: skip
    """(B, d) the tracker's action in `dynamics` from the simulated state (`tracker_target`)."""
    return tracker_target(sim, state, gains, lead).action(dynamics)


class TrackerPlanner:
    """The tracker as a planner (bicycle by default): a reference that recovers from any state."""

    def __init__(
        self, dynamics: Dynamics | str = Dynamics.BICYCLE, gains: TrackerGains = TrackerGains(), lead: int = 0
    ) -> None:
        self.name, self.dynamics, self.gains, self.lead = "tracker", Dynamics.parse(dynamics), gains, lead

    def act(self, sim: Simulator, state: SimState) -> torch.Tensor:
        lead = torch.full_like(state.t, self.lead) if self.lead else None
        return tracker_action(sim, state, self.dynamics, self.gains, lead=lead)
