"""The training reward's weights and forms (no torch here: configurations and the CLI name them).
The reward itself is the pure function `step_reward` of sim/reward_terms.py, on the facts that
sim/env.py gathers at each step."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from sim.choices import ProgressForm, RewardForm
from sim.errors import UserError
from sim.option_field import opt

PANEL = "Reward (SPEC §2)"


@dataclass(frozen=True)
class RewardConfig:
    """R = w_speed·R_speed + w_offroad·R_offroad + w_collision·R_collision + w_wrongway·R_wrongway.

    R_speed by `form` (0 where the log is invalid), v(t) the SDC's speed and v_log(t) the logged one:
    - `bounded` (ecd's): R_speed = 1 − min(|v_log(t) − v(t)| / speed_scale, 1) ∈ [0, 1], a bounded
      form of the paper's l1 speed difference: 1 when matching the logged speed, 0 beyond
      speed_scale m/s off. Every step of a clean episode earns up to w_speed, so ending an episode
      early forfeits what its remaining steps would have earned.
    - `authors` (the authors' released evaluation config, LatentDriver configs/simulate.yaml:
      speed_divergence −1, offroad −1, overlap −1, wrong-way −1, progression 0): R_speed =
      −|v_log(t) − v(t)| in m/s, unbounded. With the default weights every term is ≤ 0: falling
      behind the log costs at every step, and there is no survival bonus. Its episodes run their
      full length (PPOConfig: the end_on_* defaults follow the form).
    The other terms are 0/1 per step.
    - `carl` (after CaRL, Jaeger et al. 2025: route completion as the one reward term, infractions
      ending the episode or scaling the completion down), in place of the sum above:
      R = ΔP(t)·f_speed(t)·f_wrong(t) + w_offroad·R_offroad + w_collision·R_collision, with
      P(t) the maximum so far of the full-episode route progress in [0, 1] (the arrival metric's),
      ΔP(t) = P(t) − P(t−1) ≥ 0 (standing still or reversing earns nothing), 0 at and after the
      first offroad or collision; f_speed = 1 − min(max(v(t) − v_log(t), 0) / speed_scale, 1) (speed
      in excess of the log's, 1 where the log is invalid: WOMD has no speed limits);
      f_wrong = wrongway_factor while driving the wrong way, else 1. The failure terms are the
      terminal penalty (default −1: a whole route's progress). w_speed and w_wrongway are unused.
      An episode's return is at most the route progress it makes; failures end episodes.

    Optional, not in the paper (w_progress = 0 turns it off): + w_progress·R_progress, a progress term
    aligned with the full-episode arrival metric. With P(t) the maximum over the steps so far of the
    full-episode progress, R_progress = f(P(t)) − f(P(t−1)) ≥ 0 until the first offroad or collision;
    at that step, with progress_forfeit, R_progress = −f(P(t−1)) (the progress earned is forfeited,
    as the arrival metric does), and 0 afterwards. An episode's progress return is therefore
    f(P_max) − f(P(t₀)) without a failure and −f(P(t₀)) with one. progress_form `linear`:
    f(p) = min(p, progress_cap); `levels`: f(p) = the fraction of AR[95:75]'s levels
    τ ∈ {0.75, …, 0.95} with p > τ, so the return is the episode's AR[95:75] score (sparse).
    """

    w_speed: float = opt(1.0, "w_s, the speed term's weight (bounded, authors).", panel=PANEL)
    w_offroad: float = opt(-1.0, "w_o, per offroad step (carl: once, the terminal penalty).", panel=PANEL)
    w_collision: float = opt(-1.0, "w_c, per colliding step (carl: once, the terminal penalty).", panel=PANEL)
    w_wrongway: float = opt(-1.0, "w_w, per wrong-way step (bounded, authors).", panel=PANEL)
    speed_scale: float = opt(5.0, "bounded: R_speed = 1 - min(|dv| / this, 1) [m/s]; carl: f_speed's scale.",
                             panel=PANEL)  # fmt: skip
    w_progress: float = opt(0.0, "w_progress, the arrival-aligned progress term's weight (0: off).", panel=PANEL)
    # the arrival metric's top threshold: no reward for progress beyond it
    progress_cap: float = opt(0.95, "linear: progress beyond this earns nothing.", min=0.0, max=1.0, panel=PANEL)
    progress_forfeit: bool = opt(True, "The first offroad or collision forfeits the progress.", panel=PANEL)
    progress_form: ProgressForm = opt(ProgressForm.LINEAR, "linear: capped progress; levels: the AR[95:75] levels "
                                      "passed.", panel=PANEL)  # fmt: skip
    # R_speed's form (and, in PPOConfig, whether failures end episodes)
    form: RewardForm = opt(RewardForm.BOUNDED, "bounded: 1 - min(|dv| / scale, 1), episodes end at a failure; "
                           "authors: -|dv| m/s, full-length episodes; carl: route-progress gains x penalty factors, "
                           "episodes end at a failure (docs/ppo.md).", panel=PANEL)  # fmt: skip
    wrongway_factor: float = opt(0.5, "carl: the progress increment's factor while driving the wrong way.", min=0.0,
                                 max=1.0, panel=PANEL)  # fmt: skip
    # more terms by name, each + weight · term(config, facts): sim/reward_terms.py's registry (docs/architecture.md)
    terms: tuple[tuple[str, float], ...] = opt((), "Registered reward terms with their weights, as name=weight,... "
                                               "(sim/reward_terms.py).", panel=PANEL)  # fmt: skip

    def __post_init__(self) -> None:
        object.__setattr__(self, "progress_form", ProgressForm.parse(self.progress_form))
        object.__setattr__(self, "form", RewardForm.parse(self.form))
        if not 0.0 <= self.wrongway_factor <= 1.0:
            raise UserError(f"--reward.wrongway-factor must be in [0, 1], got {self.wrongway_factor}")
        terms = self.terms.items() if isinstance(self.terms, dict) else self.terms
        object.__setattr__(self, "terms", tuple((str(name), float(w)) for name, w in terms))
        if len({name for name, _ in self.terms}) != len(self.terms):
            raise UserError(f"--reward.terms names a term twice: {self.terms}")

    def to_dict(self) -> dict:
        """The fields, without `terms` when none: the records made before it existed stay the same."""
        out = asdict(self)
        if not self.terms:
            del out["terms"]
        else:
            out["terms"] = dict(self.terms)
        return out


def ends_at_failure(form: RewardForm | str) -> bool:
    """Whether the form's training episodes end at the first offroad or collision (bounded, carl) or
    run their full length (authors, as Waymax's episodes do)."""
    return RewardForm.parse(form) is not RewardForm.AUTHORS
