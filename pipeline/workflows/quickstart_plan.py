"""The quickstart's plan: its sizes (`QuickScale`, `scale_at`), the IL recipes, and the largest
sizes whose estimate on this machine fits the budget (`plan_for_budget`, from a calibration of
its rates and the reference cost model, pipeline/workflows/costs.py). pipeline/workflows/quickstart.py
runs the stages at those sizes; docs/quickstart.md says how the plan is made."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

from model.presets import LayoutName
from pipeline.util.input_error import InputError
from pipeline.util.replays import NO_REPLAYS, Replays
from pipeline.workflows import costs
from pipeline.workflows.calibrate import Calibration
from pipeline.workflows.replan import PLAN_FRACTION, SHIFT_LEVELS, Sizes

REFERENCE_MINUTES = 20.0  # the budget QuickScale's sizes were set for (reference 2-core CPU, docs/quickstart.md)
ROLLOUT_STEPS = 20  # PPO steps per env per iteration (tiny's)


@dataclass(frozen=True)
class ILRecipe:
    """The token layout and corrective replays of both IL runs, and how the report names them."""

    layout: LayoutName
    replays: Replays
    text: str  # as the report names it


# IL's recipe by name (QuickScale.il_recipe).
# "path-stop" (docs/results.md, "Learned planners that take their turns"): the path layout and 2 replays per
# scenario whose clock runs 0-2 s ahead of the log and whose tracker stands at the route's end; 3 epochs of it
# are about the optimiser steps of 10 epochs of the log alone and drive as well as 10 (the arm path-stop-e3).
# "path-clock-stop" (docs/results.md, "The clock in the observation"): path-stop in the path-clock layout, where the
# ego token holds the time left and the pace it needs.
# "paper": the paper's layout on the log alone (what `ecd migrate` records for a quickstart.json without one).
STOP_REPLAYS = Replays(count=2, lead_max=20, stop_decel=4.0)  # path-stop's corrective replays
IL_RECIPES = {
    "path-stop": ILRecipe(
        LayoutName.PATH,
        STOP_REPLAYS,
        "the path token layout, each scenario with 2 corrective replays that stand at the route's end",
    ),
    "path-clock-stop": ILRecipe(
        LayoutName.PATH_CLOCK,
        STOP_REPLAYS,
        "the path-clock token layout (the time left and the pace it needs observed), each scenario with 2 "
        "corrective replays that stand at the route's end",
    ),
    "paper": ILRecipe(LayoutName.PAPER, NO_REPLAYS, "the paper's token layout, the logged states alone"),
}
STAGE_NAMES = ("data", "store", "il-bicycle", "il-waypoints", "embed", "sample", "ppo", "eval", "render", "report")


@dataclass(frozen=True)
class QuickScale:
    """How big each stage is."""

    train: int = 320  # training scenarios generated
    val: int = 80  # validation scenarios generated (every evaluation uses all of them)
    il_epochs: int = 3  # per IL run (320 scenarios, 2 replays each: about 600 optimiser steps of 128 samples per epoch)
    il_recipe: str = "path-clock-stop"  # IL_RECIPES
    k: int = 64  # SNE-sampled training scenarios for PPO
    ppo_steps: int = 102_400  # env-steps (80 iterations of 64 envs x 20 steps)
    ppo_envs: int = 64
    seed: int = 0

    def to_dict(self) -> dict:
        """The fields, without il_recipe when it is "paper" (the records made before it existed stay the same)."""
        out = asdict(self)
        if out["il_recipe"] == "paper":
            del out["il_recipe"]
        return out


def scale_at(f: float, ppo_boost: float = 1.0) -> QuickScale:
    """QuickScale's sizes times f: every size (scenarios, K, env-steps) in proportion, with floors
    that keep each stage meaningful (a scenario run per network family, a t-SNE pool, two PPO
    iterations). Below f = 1 IL's epochs shrink too (to at least 2), because the floor on the
    scenarios would otherwise leave IL most of a small budget. ppo_boost multiplies the env-steps
    alone (a PPO faster than the rest of the machine: `plan_for_budget`)."""
    base = QuickScale()
    per_iteration = base.ppo_envs * ROLLOUT_STEPS
    return replace(
        base,
        train=max(40, round(base.train * f)),
        il_epochs=min(base.il_epochs, max(2, round(base.il_epochs * f))),
        val=max(10, round(base.val * f)),
        k=max(8, round(base.k * f)),
        ppo_steps=max(2, round(base.ppo_steps * f * ppo_boost / per_iteration)) * per_iteration,
    )


def check_budget(minutes: float) -> None:
    if not minutes > 0:
        raise InputError(f"--budget-minutes must be > 0, got {minutes:g}")


def scale_for_budget(minutes: float) -> QuickScale:
    """The sizes for a budget on the reference machine as the sizes were first set: in proportion
    to it (f = minutes / 20). What a quickstart.json without a calibration (made before there was
    one) was run with."""
    check_budget(minutes)
    return scale_at(minutes / REFERENCE_MINUTES)


@dataclass(frozen=True)
class Plan:
    """The sizes of a quickstart and their estimates on this machine."""

    budget_minutes: float
    scale: QuickScale
    estimates: dict[str, float]  # seconds per stage on this machine
    speed: costs.Speed  # this machine against the reference one, per kind of work
    calibration_s: float = 0.0  # spent before the first stage
    f: float | None = None  # the proportion of QuickScale solved for (None: sizes recorded or given)
    ppo_boost: float = 1.0

    @property
    def total_s(self) -> float:
        return self.calibration_s + sum(self.estimates.values())

    def to_dict(self) -> dict:
        return {"fraction": PLAN_FRACTION, "f": self.f, "ppo_boost": self.ppo_boost, "speed": asdict(self.speed),
                "estimates": {k: round(v, 1) for k, v in self.estimates.items()},
                "total_s": round(self.total_s, 1)}  # fmt: skip

    def lines(self) -> list[str]:
        """The plan as printed before the first stage."""
        s, iterations = self.scale, self.scale.ppo_steps // (self.scale.ppo_envs * ROLLOUT_STEPS)
        sp = self.speed
        out = [f"plan for {self.budget_minutes:g} minutes: {s.train} training and {s.val} validation scenarios, "
               f"IL {s.il_epochs} epochs per action space, K = {s.k}, PPO {s.ppo_steps:,} env-steps ({iterations} "
               f"iterations of {s.ppo_envs} envs x {ROLLOUT_STEPS} steps)",
               f"  speed against the reference machine: host {sp.host:.2f}, IL {sp.il:.2f}, PPO {sp.ppo:.2f}, "
               f"eval {sp.eval:.2f}" + (f"; PPO env-steps x{self.ppo_boost:.2f} (PPO faster than IL predicts)"
                                        if self.ppo_boost > 1 else "")]  # fmt: skip
        out += [f"  {name:<13} {fmt_s(sec):>7}" for name, sec in self.estimates.items()]
        out.append(f"  {'estimate':<13} {fmt_s(self.total_s):>7} (calibration {fmt_s(self.calibration_s)} included) "
                   f"of a {fmt_s(self.budget_minutes * 60)} budget")  # fmt: skip
        if self.total_s > self.budget_minutes * 60:
            out.append(f"note: the smallest sizes need about {fmt_s(self.total_s)} here, more than the budget")
        return out


def plan_for_budget(minutes: float, calibration: Calibration | None) -> Plan:
    """The largest sizes `scale_at(f)` whose estimate on the calibrated machine, the calibration's
    own seconds included, fits PLAN_FRACTION of the budget (the floors when none fits). A function
    of (budget, measured rates) alone. PPO's env-steps are boosted by its speed over IL's (at least
    1): a PPO faster than the machine's model speed predicts spends its saving on env-steps, not on
    every stage; a slower one shrinks every size alike. None: the reference machine, no calibration."""
    check_budget(minutes)
    speed = costs.Speed.measured(calibration.rates()) if calibration else costs.Speed()
    spent = calibration.seconds if calibration else 0.0
    boost = max(1.0, speed.ppo / speed.il)
    target = PLAN_FRACTION * minutes * 60 - spent

    def total(f: float) -> float:
        return sum(estimates(scale_at(f, boost), speed).values())

    lo, hi = 0.0, 1.0
    if total(lo) <= target:
        while total(hi) <= target and hi < 1e4:
            lo, hi = hi, 2 * hi
        for _ in range(60):  # the estimate only grows with f: bisect to the largest f that fits
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if total(mid) <= target else (lo, mid)
    scale = scale_at(lo, boost)
    return Plan(minutes, scale, estimates(scale, speed), speed, spent, round(lo, 6), round(boost, 4))


def first_sizes(s: QuickScale) -> Sizes:
    """The sizes a plan gives the stages after the store (before any re-plan)."""
    return Sizes(s.il_epochs, s.il_epochs, s.ppo_steps, s.val, SHIFT_LEVELS)


def estimates(s: QuickScale, speed: costs.Speed | None = None, sizes: Sizes | None = None) -> dict[str, float]:
    """Seconds per stage: the reference 2-core CPU's (pipeline/workflows/costs.py, the model `ecd
    reproduce` uses too: the quickstart's sizes at its rates, measured by a whole `make run`), each
    divided by this machine's speed at its kind of work (all 1: the reference machine). sizes: what
    the stages after the store are given (default: the plan's, `first_sizes`)."""
    sp, z = speed or costs.Speed(), sizes or first_sizes(s)
    evaluations = z.eval_scenarios * (5 * 2 + 3 * len(z.shifts))  # 5 planners x 2 agent settings + 3 learned x shifts
    n = s.train + s.val
    recipe = IL_RECIPES[s.il_recipe]
    slower = costs.LAYOUT_COST[recipe.layout]  # the layout's PPO and evaluation against the paper's

    def il(epochs: int) -> float:
        return costs.il_seconds("tiny", "cpu", s.train, epochs, replays=recipe.replays.count) / sp.il

    return {
        "data": costs.synth_seconds(s.train, s.val) / sp.host, "store": costs.ingest_seconds(n) / sp.host,
        "il-bicycle": il(z.il_bicycle_epochs), "il-waypoints": il(z.il_waypoints_epochs),
        "embed": costs.embed_seconds("tiny", "cpu", s.train) / sp.il,
        "sample": costs.sample_seconds("sne", s.train) / sp.host,
        "ppo": costs.ppo_seconds("tiny", "cpu", z.ppo_steps, s.ppo_envs) * slower.ppo / sp.ppo,
        "eval": costs.eval_seconds("tiny", "cpu", evaluations) * slower.eval / sp.eval,
        "render": 5.0 * slower.eval / sp.eval,
        "report": 1.0 / sp.host,
    }  # fmt: skip


def fmt_s(seconds: float) -> str:
    m, s = divmod(round(seconds), 60)
    return f"{m}m{s:02d}s" if m else f"{s}s"
