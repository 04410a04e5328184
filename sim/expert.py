"""Expert actions from the log: the dynamics inverse applied to consecutive logged states.

`log_actions` is open loop (log t -> log t+1, for every object: IL labels, kinematic checks);
the closed-loop expert planner, which starts from the *simulated* state at t, is
`Simulator.expert_action`.
"""

from __future__ import annotations

import torch

from sim.dynamics import KinematicState, bicycle_inverse, delta_inverse
from sim.scenario import Trajectory


def log_actions(log: Trajectory, dynamics: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(actions (B, A, T-1, d), valid (B, A, T-1)): inverse dynamics from step t to t+1 of the log.

    d = 2 (a, κ) for "bicycle", 3 (Δx, Δy, Δyaw) for "delta"; valid where both steps are valid
    (actions are 0 elsewhere).
    """
    xyz, yaw, vel, ok = log.xyz, log.yaw, log.vel, log.valid
    cur = KinematicState(xyz[..., :-1, 0], xyz[..., :-1, 1], yaw[..., :-1], vel[..., :-1, 0], vel[..., :-1, 1])
    nxt = KinematicState(xyz[..., 1:, 0], xyz[..., 1:, 1], yaw[..., 1:], vel[..., 1:, 0], vel[..., 1:, 1])
    both = ok[..., :-1] & ok[..., 1:]
    if dynamics == "bicycle":
        return bicycle_inverse(cur, nxt, ok[..., :-1], ok[..., 1:]), both
    if dynamics == "delta":
        return delta_inverse(cur, nxt, ok[..., :-1], ok[..., 1:]), both
    raise ValueError(f"unknown dynamics {dynamics!r}")
