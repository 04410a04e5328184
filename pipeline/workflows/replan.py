"""The quickstart's re-plan: after each stage, the pace of the stages run so far against their
estimates, the end it projects for the stages left, and, when that end falls beyond the budget,
smaller sizes for the stages not yet started (pipeline/workflows/quickstart.py calls it).

The calibration measures the machine in its first seconds; a host whose speed moves (or a stage
slowed mid-way) makes the stages run slower than planned. The data and the store fix the
scenarios; what is left to shrink is the work per scenario:

    il-bicycle, il-waypoints   IL epochs                       floor 1
    ppo                        PPO env-steps                   floor 2 iterations
    eval                       validation scenarios evaluated  floor min(val, EVAL_FLOOR)
                               the LIGHT and HEAVY shift settings (dropped last)

Pace: measured over estimated seconds of the latest finished stages whose estimates add up to at
least RECENT_S (the most recent speed, not the mean since the start, which a late slow-down
hides). Projected end: the seconds spent so far plus pace x the estimates of the stages left at
their current sizes. Above REPLAN_ABOVE of the budget, the pending stages get the plan's sizes
times one factor g (each with its floor), the largest g whose projection fits PLAN_FRACTION of the
budget; when not even the floors fit, the shift settings are dropped too, and when that does not
fit either the re-plan says so (`fits` False) and the floors run. After a cut, a stage that ran at
a better pace lets the re-plan give back (the largest fit again, when it gives some stage more,
none less, and either all the plan's sizes or at least GIVE_BACK_AT_LEAST of the budget), never
past the plan's sizes: a slow stretch costs the stages that ran during it, not the whole rest of
the run. A projection inside the budget at the plan's sizes changes nothing, so
a run at its planned pace keeps its plan, and a faster one ends early rather than growing stages
whose cost it has not measured.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace

REPLAN_ABOVE = 0.95  # of the budget: a projected end beyond it re-plans
PLAN_FRACTION = 0.9  # of the budget that a re-plan's projection may fill (the first plan's too)
RECENT_S = 60.0  # the pace is measured over the latest stages whose estimates sum to at least this
GIVE_BACK_AT_LEAST = 0.02  # of the budget: a give-back smaller than this (rounding's few scenarios) is not made
EVAL_FLOOR = 20  # validation scenarios an evaluation keeps at least
SHIFT_LEVELS = ("light", "heavy")


@dataclass(frozen=True)
class Sizes:
    """What the stages after the store are given: the plan's, then each re-plan's."""

    il_bicycle_epochs: int
    il_waypoints_epochs: int
    ppo_steps: int  # env-steps, a whole number of iterations
    eval_scenarios: int  # validation scenarios evaluated (spread over the split when fewer than all)
    shifts: tuple[str, ...] = SHIFT_LEVELS  # Ego-Shift settings evaluated (of SHIFT_LEVELS)

    def to_dict(self) -> dict:
        return asdict(self) | {"shifts": list(self.shifts)}

    @classmethod
    def from_dict(cls, d: dict) -> Sizes:
        return cls(**{**d, "shifts": tuple(d.get("shifts", SHIFT_LEVELS))})


# Which sizes each stage runs with (a stage's sizes are fixed when it starts)
STAGE_SIZES = {"il-bicycle": ("il_bicycle_epochs",), "il-waypoints": ("il_waypoints_epochs",), "ppo": ("ppo_steps",),
               "eval": ("eval_scenarios", "shifts")}  # fmt: skip
# The counted sizes as people read them: (stage, field, unit)
COUNTS = (("il-bicycle", "il_bicycle_epochs", "epochs"), ("il-waypoints", "il_waypoints_epochs", "epochs"),
          ("ppo", "ppo_steps", "env-steps"), ("eval", "eval_scenarios", "scenarios"))  # fmt: skip


@dataclass(frozen=True)
class Floors:
    il_epochs: int = 1
    ppo_steps: int = 2  # env-steps of two iterations (set by the caller)
    eval_scenarios: int = EVAL_FLOOR


@dataclass(frozen=True)
class Replan:
    """One re-plan, as quickstart's replans.json records it."""

    after: str  # the last stage finished when it was made (it is made before the next stage with sizes)
    elapsed_s: float  # spent when it was made (calibration included)
    pace: float  # measured / estimated seconds of the recent stages
    projected_s: float  # the end the sizes before it projected at that pace
    target_s: float  # the end it planned for (PLAN_FRACTION of the budget)
    planned_s: float  # the end its sizes project
    before: Sizes
    sizes: Sizes
    fits: bool  # False: not even the floors (and no shifts) fit the budget

    def to_dict(self) -> dict:
        d = asdict(self)
        return d | {"before": self.before.to_dict(), "sizes": self.sizes.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> Replan:
        return cls(**{**d, "before": Sizes.from_dict(d["before"]), "sizes": Sizes.from_dict(d["sizes"])})

    def changes(self) -> list[str]:
        """What changed, as a person reads it: "il-waypoints 10 -> 6 epochs"."""
        b, a, out = self.before, self.sizes, []
        for name, field, unit in COUNTS:
            x, y = getattr(b, field), getattr(a, field)
            if x != y:
                out.append(f"{name} {x:,} -> {y:,} {unit}")
        if dropped := [s for s in b.shifts if s not in a.shifts]:
            out.append(f"eval without the {' and '.join(s.upper() for s in dropped)} shift")
        if back := [s for s in a.shifts if s not in b.shifts]:
            out.append(f"eval with the {' and '.join(s.upper() for s in back)} shift again")
        return out

    def line(self) -> str:
        head = (f"re-plan after {self.after}: the stages ran at {self.pace:.2f}x their estimates, projecting "
                f"{fmt_s(self.projected_s)} against a {fmt_s(self.target_s / PLAN_FRACTION)} budget")  # fmt: skip
        cuts = ", ".join(self.changes()) or "nothing left to shrink"
        tail = "" if self.fits else "; the floors do not fit either: the stages left run at their floors"
        return f"{head}: {cuts} (now {fmt_s(self.planned_s)}){tail}"


def fmt_s(seconds: float) -> str:
    m, s = divmod(round(seconds), 60)
    return f"{m}m{s:02d}s" if m else f"{s}s"


def pace(finished: Sequence[tuple[str, float, float]]) -> float:
    """Measured / estimated seconds over the latest finished stages whose estimates sum to at least
    RECENT_S (all of them when they sum to less). finished: (stage, seconds, estimate) in order."""
    measured = estimated = 0.0
    for _, seconds, estimate in reversed(finished):
        measured, estimated = measured + seconds, estimated + estimate
        if estimated >= RECENT_S:
            break
    return measured / estimated if estimated > 0 else 1.0


def shrink(sizes: Sizes, pending: Sequence[str], g: float, floors: Floors, iteration: int) -> Sizes:
    """The pending stages' sizes times g (at least their floors, at most what they had); iteration:
    PPO's env-steps per iteration (its sizes stay whole iterations)."""

    def scaled(value: int, floor: int) -> int:
        return max(min(floor, value), min(value, round(value * g)))

    out = sizes
    if "il-bicycle" in pending:
        out = replace(out, il_bicycle_epochs=scaled(sizes.il_bicycle_epochs, floors.il_epochs))
    if "il-waypoints" in pending:
        out = replace(out, il_waypoints_epochs=scaled(sizes.il_waypoints_epochs, floors.il_epochs))
    if "ppo" in pending:
        iterations = scaled(sizes.ppo_steps // iteration, max(1, floors.ppo_steps // iteration))
        out = replace(out, ppo_steps=iterations * iteration)
    if "eval" in pending:
        out = replace(out, eval_scenarios=scaled(sizes.eval_scenarios, floors.eval_scenarios))
    return out


def _grows(new: Sizes, old: Sizes) -> bool:
    """new gives some stage more and none less than old."""
    more = [getattr(new, f) - getattr(old, f) for _, f, _ in COUNTS] + [len(set(new.shifts)) - len(set(old.shifts))]
    return min(more) >= 0 and max(more) > 0 and set(old.shifts) <= set(new.shifts)


def replan(
    after: str,
    sizes: Sizes,
    first: Sizes,
    pending: Sequence[str],
    finished: Sequence[tuple[str, float, float]],
    elapsed_s: float,
    budget_s: float,
    estimate: Callable[[Sizes], dict[str, float]],
    floors: Floors,
    iteration: int,
) -> Replan | None:
    """The re-plan after stage `after` (None: nothing changes).

    sizes: the current ones; first: the plan's, which a re-plan scales (so a run that falls behind
    and then catches up grows back towards them, never past them); pending: the stages not yet
    started, in order; finished: (stage, seconds, estimate) of those run (in this invocation or an
    earlier one); estimate(sizes): each stage's seconds on this machine at those sizes (the
    calibrated estimate); iteration: PPO's env-steps per iteration.

    Behind (the projection at the current sizes beyond REPLAN_ABOVE of the budget): the largest
    fit, smaller. Otherwise, after an earlier cut: the largest fit when it gives back to some stage
    and takes from none. A run at its planned pace keeps its plan."""
    rate = pace(finished)

    def projected(s: Sizes) -> float:
        est = estimate(s)
        return elapsed_s + rate * sum(est[name] for name in pending)

    before = projected(sizes)
    behind = before > REPLAN_ABOVE * budget_s
    target = PLAN_FRACTION * budget_s
    fields = {f for name in pending for f in STAGE_SIZES.get(name, ())}
    base = replace(sizes, **{f: getattr(first, f) for f in fields})  # the pending stages at the plan's sizes
    candidates = [base]
    if "eval" in pending and base.shifts:
        candidates.append(replace(base, shifts=()))
    new, fits = None, False
    for start in candidates:
        if projected(shrink(start, pending, 0.0, floors, iteration)) > target:
            continue
        lo, hi = 0.0, 1.0
        if projected(shrink(start, pending, 1.0, floors, iteration)) <= target:
            lo = 1.0
        for _ in range(40 if lo < 1.0 else 0):  # the projection only grows with g: the largest g that fits
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if projected(shrink(start, pending, mid, floors, iteration)) <= target else (lo, mid)
        new, fits = shrink(start, pending, lo, floors, iteration), True
        break
    if new is None:
        new = shrink(candidates[-1], pending, 0.0, floors, iteration)
    worth = new == base or projected(new) - before >= GIVE_BACK_AT_LEAST * budget_s  # all back, or enough
    if not behind and not (fits and _grows(new, sizes) and worth):
        return None
    return Replan(after, round(elapsed_s, 1), round(rate, 4), round(before, 1), round(target, 1),
                  round(projected(new), 1), sizes, new, fits)  # fmt: skip
