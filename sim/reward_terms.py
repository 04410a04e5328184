"""The training reward as a pure function of one step's facts.

`RewardConfig` (sim/reward.py, without torch so that the CLI can name it) declares the forms and
weights; `Simulator.step` (sim/env.py) gathers one step's `StepFacts` and adds `step_reward` to
the step.

A new reward term joins by one module: a function (RewardConfig, StepFacts) -> (B,) registered
with `@reward_term("name")`, weighed by `--reward.terms name=w` (RewardConfig.terms; in a config
file `[reward.terms]`). The module is imported by the code that uses it, or named in its package's
entry points (group `ecd.reward_terms`, loaded when a simulator first checks its terms). A term
that needs a fact the step does not gather yet adds a StepFacts field here. tests/test_reward_terms.py
adds one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from sim.choices import ProgressForm, RewardForm
from sim.errors import UserError
from sim.protocol import ARRIVAL_THRESHOLDS
from sim.registry import Registry
from sim.reward import RewardConfig

ENTRY_POINTS = "ecd.reward_terms"


@dataclass(frozen=True)
class StepFacts:
    """What one step's reward reads, each (B,): the SDC after the step at t and the log at t."""

    speed: torch.Tensor  # the SDC's speed [m/s]
    log_speed: torch.Tensor  # the logged SDC's speed [m/s]
    log_ok: torch.Tensor  # bool: the log is valid at t
    offroad: torch.Tensor  # bool: offroad at this step
    overlap: torch.Tensor  # bool: a collision at this step
    wrong: torch.Tensor  # bool: wrong-way at this step
    failed_before: torch.Tensor  # bool: offroad or a collision at an earlier step
    progress_before: torch.Tensor  # P(t−1): the maximum full-episode route progress before this step, in [0, 1]
    progress_after: torch.Tensor  # P(t): the same after it


Term = Callable[[RewardConfig, "StepFacts"], torch.Tensor]  # (config, facts) -> (B,)
REWARD_TERMS = Registry("reward term", ENTRY_POINTS)  # name -> Term


def reward_term(name: str) -> Callable[[Term], Term]:
    """Register a reward term under `name` (RewardConfig.terms weighs it)."""
    return lambda fn: REWARD_TERMS.add(name, fn)


def check_terms(r: RewardConfig) -> None:
    """Refuse a configuration that weighs a term no module registered (before any step is run)."""
    if r.terms:
        REWARD_TERMS.load()
    unknown = [name for name, _ in r.terms if name not in REWARD_TERMS]
    if unknown:
        known = ", ".join(sorted(REWARD_TERMS)) or "none"
        raise UserError(f"--reward.terms: unknown reward term {unknown[0]!r} (registered: {known})")


def step_reward(r: RewardConfig, f: StepFacts) -> torch.Tensor:
    """(B,) the reward of one step (RewardConfig's docstring defines every term)."""
    reward = carl_reward(r, f) if r.form is RewardForm.CARL else speed_reward(r, f)
    if r.w_progress:
        reward = reward + r.w_progress * progress_reward(r, f)
    for name, weight in r.terms:
        reward = reward + weight * REWARD_TERMS[name](r, f)
    return reward


def speed_reward(r: RewardConfig, f: StepFacts) -> torch.Tensor:
    """(B,) the `bounded` or `authors` form: the speed term and the failure penalties."""
    if r.form is RewardForm.AUTHORS:
        speed_term = -(f.log_speed - f.speed).abs()  # m/s
    else:
        speed_term = 1.0 - ((f.log_speed - f.speed).abs() / r.speed_scale).clamp(max=1.0)
    speed_term = torch.where(f.log_ok, speed_term, torch.zeros_like(speed_term))
    dtype = f.speed.dtype
    return (
        r.w_speed * speed_term
        + r.w_offroad * f.offroad.to(dtype)
        + r.w_collision * f.overlap.to(dtype)
        + r.w_wrongway * f.wrong.to(dtype)
    )


def carl_reward(r: RewardConfig, f: StepFacts) -> torch.Tensor:
    """(B,) the `carl` form: the gain in maximum route progress, scaled down by speed in excess of
    the log's and by wrong-way driving, plus the failure penalties."""
    gain = f.progress_after - f.progress_before
    failed = f.failed_before | f.offroad | f.overlap
    gain = torch.where(failed, torch.zeros_like(gain), gain)
    excess = (f.speed - f.log_speed).clamp(min=0.0)
    f_speed = torch.where(f.log_ok, 1.0 - (excess / r.speed_scale).clamp(max=1.0), torch.ones_like(excess))
    f_wrong = torch.where(f.wrong, torch.full_like(gain, r.wrongway_factor), torch.ones_like(gain))
    dtype = f.speed.dtype
    return gain * f_speed * f_wrong + r.w_offroad * f.offroad.to(dtype) + r.w_collision * f.overlap.to(dtype)


def progress_reward(r: RewardConfig, f: StepFacts) -> torch.Tensor:
    """(B,) R_progress: the gain in f(maximum full-episode progress); what was earned is forfeited at
    the first offroad or collision, nothing is earned after it."""
    before, after = f.progress_before, f.progress_after
    if r.progress_form is ProgressForm.LEVELS:  # f(p): the fraction of AR[95:75]'s levels passed
        levels = before.new_tensor(ARRIVAL_THRESHOLDS)
        before, after = ((p[:, None] > levels).to(p.dtype).mean(-1) for p in (before, after))
    else:  # f(p) = min(p, cap)
        before, after = before.clamp(max=r.progress_cap), after.clamp(max=r.progress_cap)
    fails = f.offroad | f.overlap
    gain = torch.where(f.failed_before | fails, torch.zeros_like(after), after - before)
    if r.progress_forfeit:
        gain = torch.where(fails & ~f.failed_before, -before, gain)
    return gain
