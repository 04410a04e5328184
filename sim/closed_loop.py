"""Closed-loop rollouts and episode aggregation (AR, OR, CR, PR).

`rollout` drives any planner (sim/planners.py, model/planner.py: `act(sim, state)` -> action
(B, action_dim)) until every scenario of the batch has ended (one host sync per step for that
check) and stacks the per-step outputs; with record=True it also keeps every object's pose per
step (for rendering only). `episode_flags` gives every per-episode column either protocol needs;
sim/protocol.py says which columns each protocol's metrics average (`rates` and the evaluator's
intervals both read it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from sim.choices import Protocol
from sim.env import SimState, Simulator, StepOutput
from sim.protocol import ARRIVAL_THRESHOLDS, EPISODE_METRICS, Fold, metrics, threshold_column

if TYPE_CHECKING:
    from sim.planners import Planner


@dataclass(frozen=True)
class Trace:
    """Recorded poses, S+1 states (initial state first)."""

    xyz: torch.Tensor  # (B, A, S+1, 3)
    yaw: torch.Tensor  # (B, A, S+1)
    valid: torch.Tensor  # (B, A, S+1)
    t: torch.Tensor  # (B, S+1)


@dataclass(frozen=True)
class Rollout:
    final: SimState
    steps: dict[str, torch.Tensor]  # StepOutput fields stacked on dim 1: (B, S)
    trace: Trace | None


def rollout(sim: Simulator, planner: Planner, state: SimState | None = None, record: bool = False) -> Rollout:
    if planner.dynamics != sim.config.dynamics:
        raise ValueError(f"planner {planner.name} acts with {planner.dynamics}, the simulator {sim.config.dynamics}")
    state = sim.reset() if state is None else state
    horizon = sim.config.last_step - sim.config.first_step
    outputs: list[StepOutput] = []
    poses = [(state.xyz, state.yaw, state.valid, state.t)] if record else []
    for _ in range(horizon):
        if bool(state.done.all()):
            break
        state, out = sim.step(state, planner.act(sim, state))
        outputs.append(out)
        if record:
            poses.append((state.xyz, state.yaw, state.valid, state.t))
    names = StepOutput.__dataclass_fields__.keys()
    steps = {n: torch.stack([getattr(o, n) for o in outputs], dim=1) for n in names} if outputs else {}
    trace = None
    if record:
        xyz, yaw, valid, t = zip(*poses, strict=True)
        trace = Trace(torch.stack(xyz, 2), torch.stack(yaw, 2), torch.stack(valid, 2), torch.stack(t, 1))
    return Rollout(state, steps, trace)


def episode_flags(state: SimState) -> dict[str, torch.Tensor]:
    """Per-episode results (B,) from a final state: the columns of both protocols, then those of the
    registered metrics (sim/protocol.py)."""
    steps = state.steps.clamp(min=1)
    clean = ~state.offroad & ~state.collision
    reached = {threshold_column(tau): (state.log_progress_max > tau) & clean for tau in ARRIVAL_THRESHOLDS}
    return {
        "arrived": state.arrived,
        "offroad": state.offroad,
        "collision": state.collision,
        "progress": state.progress,
        **reached,
        "ar_mean": torch.stack(list(reached.values())).to(state.progress.dtype).mean(0),
        "log_progress": state.log_progress,
        "log_progress_max": state.log_progress_max,
        "wrong_way": state.wrong_way,
        "infeasible": state.infeasible,
        "arrival_step": state.arrival_step,
        "first_offroad": state.first_offroad,
        "first_collision": state.first_collision,
        "steps": state.steps,
        "mean_log_divergence": state.log_div_sum / steps,
        "reward": state.reward_sum,
        **registered_columns(state, steps),
    }


def registered_columns(state: SimState, steps: torch.Tensor) -> dict[str, torch.Tensor]:
    """The registered episode metrics' columns (B,) from their accumulators (sim/protocol.py Fold)."""
    registered = list(EPISODE_METRICS.values())
    if state.metric_acc.shape[1] != len(registered):
        raise ValueError(f"the state keeps {state.metric_acc.shape[1]} registered metrics, {len(registered)} are "
                         "registered now: register metrics before making the simulator")  # fmt: skip
    out = {}
    for k, m in enumerate(registered):
        acc = state.metric_acc[:, k]
        out[m.metric.column] = acc > 0 if m.fold is Fold.ANY else acc / steps if m.fold is Fold.MEAN else acc
    return out


def rates(flags: dict[str, torch.Tensor], protocol: Protocol | str = Protocol.FULL_EPISODE) -> dict[str, float]:
    """The protocol's metrics (AR[95:75], AR90, OR, CR, PR or AR, OR, CR, PR) in percent."""
    n = flags["arrived"].numel()
    pct = lambda v: 100.0 * float(v.to(torch.float64).mean()) if n else float("nan")  # noqa: E731
    return {m.name: pct(flags[m.column]) for m in metrics(protocol)} | {"episodes": n}
