"""The quickstart's re-plan (pipeline/workflows/replan.py) and the stage loop that applies it: a
run at its planned pace keeps its plan; a run whose stages slow down mid-way re-plans the stages
not yet started and ends inside the budget; a resumed run keeps the sizes its started stages had.

The loop runs on a fake clock: each faked stage takes `pace x` its calibrated estimate at the sizes
it was given, so what is measured is the planning, not this machine."""

from __future__ import annotations

import json
from dataclasses import replace
from typing import ClassVar

import pytest

from pipeline.util.input_error import InputError
from pipeline.workflows import quickstart as qs_module
from pipeline.workflows import quickstart_plan
from pipeline.workflows.calibrate import Calibration
from pipeline.workflows.costs import CALIBRATION_REFERENCE
from pipeline.workflows.quickstart import Quickstart, QuickstartConfig, parse_slow
from pipeline.workflows.quickstart_plan import STAGE_NAMES, first_sizes
from pipeline.workflows.replan import (
    PLAN_FRACTION,
    REPLAN_ABOVE,
    STAGE_SIZES,
    Floors,
    Replan,
    Sizes,
    pace,
    replan,
    shrink,
)

ITERATION = 64 * 20  # env-steps per PPO iteration
SIZES = Sizes(10, 10, 80 * ITERATION, 90)
PENDING = ["il-waypoints", "embed", "sample", "ppo", "eval", "render", "report"]


def estimate(z: Sizes) -> dict[str, float]:
    """A linear toy cost model: 30 s per IL epoch, 3 s per PPO iteration, 0.1 s per evaluated episode."""
    evaluations = z.eval_scenarios * (10 + 3 * len(z.shifts))
    return {"data": 60.0, "store": 10.0, "il-bicycle": 30.0 * z.il_bicycle_epochs,
            "il-waypoints": 30.0 * z.il_waypoints_epochs, "embed": 3.0, "sample": 10.0,
            "ppo": 3.0 * z.ppo_steps / ITERATION, "eval": 0.1 * evaluations, "render": 5.0, "report": 1.0}  # fmt: skip


def finished_at(rates: dict[str, float]) -> list[tuple[str, float, float]]:
    est = estimate(SIZES)
    return [(n, rates[n] * est[n], est[n]) for n in rates]


def test_the_pace_is_the_latest_minute_of_estimated_work():
    # data 60 s at 1x, then store 10 s and il-bicycle 300 s at 2x: the latest >= 60 s of estimates is il-bicycle alone
    done = finished_at({"data": 1.0, "store": 2.0, "il-bicycle": 2.0})
    assert pace(done) == pytest.approx(2.0)
    assert pace(done[:1]) == pytest.approx(1.0)
    assert pace(done[:2]) == pytest.approx((60 + 20) / 70)  # store alone is < 60 s: data joins it
    assert pace([]) == 1.0


def test_a_run_at_its_planned_pace_keeps_its_plan():
    done = finished_at({"data": 1.0, "store": 1.0, "il-bicycle": 1.0})
    elapsed = sum(s for _, s, _ in done)
    budget = (elapsed + sum(estimate(SIZES)[n] for n in PENDING)) / PLAN_FRACTION  # the plan fills 90 %
    assert replan("il-bicycle", SIZES, SIZES, PENDING, done, elapsed, budget, estimate, Floors(), ITERATION) is None
    # noise of a few per cent does not re-plan either (the trigger is REPLAN_ABOVE of the budget)
    done = finished_at({"data": 1.0, "store": 1.0, "il-bicycle": 1.04})
    assert replan("il-bicycle", SIZES, SIZES, PENDING, done, elapsed, budget, estimate, Floors(), ITERATION) is None


def test_a_slower_run_shrinks_the_stages_left_to_fit_the_budget():
    done = finished_at({"data": 1.0, "store": 1.0, "il-bicycle": 2.0})
    elapsed = sum(s for _, s, _ in done)
    budget = 1200.0
    r = replan("il-bicycle", SIZES, SIZES, PENDING, done, elapsed, budget, estimate, Floors(), ITERATION)
    assert r is not None and r.fits and r.pace == pytest.approx(2.0)
    assert r.projected_s > REPLAN_ABOVE * budget
    # the projection at the new sizes, recomputed by hand, fits 90 % of the budget
    est = estimate(r.sizes)
    assert elapsed + 2.0 * sum(est[n] for n in PENDING) <= PLAN_FRACTION * budget
    assert r.planned_s == pytest.approx(elapsed + 2.0 * sum(est[n] for n in PENDING), abs=0.1)
    z = r.sizes
    assert z.il_bicycle_epochs == SIZES.il_bicycle_epochs  # started already: not pending, unchanged
    assert 1 <= z.il_waypoints_epochs < SIZES.il_waypoints_epochs and z.ppo_steps < SIZES.ppo_steps
    assert z.ppo_steps % ITERATION == 0 and z.eval_scenarios < SIZES.eval_scenarios
    assert z.shifts == SIZES.shifts  # the shifts go only when the floors do not fit
    # the largest fit: a little more of every size would not fit
    bigger = shrink(SIZES, PENDING, (z.ppo_steps / ITERATION + 2) / (SIZES.ppo_steps / ITERATION), Floors(), ITERATION)
    assert elapsed + 2.0 * sum(estimate(bigger)[n] for n in PENDING) > PLAN_FRACTION * budget
    assert "il-waypoints 10 -> " in r.line() and "env-steps" in r.line()
    assert Replan.from_dict(json.loads(json.dumps(r.to_dict()))) == r


def test_when_not_even_the_floors_fit_the_shifts_go_and_the_replan_says_so():
    done = finished_at({"data": 1.0, "store": 1.0, "il-bicycle": 2.0})
    elapsed = sum(s for _, s, _ in done)
    floors = Floors(ppo_steps=2 * ITERATION)
    # budget where the floors fit only without the shift settings
    floor = shrink(SIZES, PENDING, 0.0, floors, ITERATION)
    no_shift = replace(floor, shifts=())
    tight = (elapsed + 2.0 * sum(estimate(no_shift)[n] for n in PENDING) + 1) / PLAN_FRACTION
    r = replan("il-bicycle", SIZES, SIZES, PENDING, done, elapsed, tight, estimate, floors, ITERATION)
    assert r.fits and r.sizes.shifts == () and "without the LIGHT and HEAVY shift" in r.line()
    r = replan("il-bicycle", SIZES, SIZES, PENDING, done, elapsed, elapsed, estimate, floors, ITERATION)  # already over
    assert not r.fits and r.sizes == no_shift and "the floors do not fit either" in r.line()
    assert r.sizes.il_waypoints_epochs == 1 and r.sizes.ppo_steps == 2 * ITERATION and r.sizes.eval_scenarios == 20


def test_a_run_that_catches_up_gets_back_towards_the_plan_but_never_past_it():
    done = finished_at({"data": 1.0, "store": 1.0, "il-bicycle": 2.0})
    elapsed = sum(s for _, s, _ in done)
    cut = replan("il-bicycle", SIZES, SIZES, PENDING, done, elapsed, 1200.0, estimate, Floors(), ITERATION).sizes
    # il-waypoints then ran at its estimate: the latest minute's pace is 1 again, and PPO and eval get some back
    later = [*done, ("il-waypoints", 30.0 * cut.il_waypoints_epochs, 30.0 * cut.il_waypoints_epochs)]
    rest = PENDING[1:]
    elapsed2 = elapsed + later[-1][1]
    r = replan("il-waypoints", cut, SIZES, rest, later, elapsed2, 1200.0, estimate, Floors(), ITERATION)
    assert r is not None and r.fits and r.pace == pytest.approx(1.0)
    assert cut.ppo_steps < r.sizes.ppo_steps <= SIZES.ppo_steps and cut.eval_scenarios < r.sizes.eval_scenarios
    assert r.sizes.il_waypoints_epochs == cut.il_waypoints_epochs  # started: kept
    assert elapsed2 + sum(estimate(r.sizes)[n] for n in rest) <= PLAN_FRACTION * 1200.0
    assert "ppo " in r.line() and "->" in r.line()
    # with a budget so large that the plan's sizes fit, they come back in full, and no further
    r = replan("il-waypoints", cut, SIZES, rest, later, elapsed2, 1e5, estimate, Floors(), ITERATION)
    assert r.sizes == replace(SIZES, il_waypoints_epochs=cut.il_waypoints_epochs)
    # on pace but inside the band (fits 95 %, not 90 %): a cut run is left as it is, not grown or cut again
    tight = (elapsed2 + sum(estimate(cut)[n] for n in rest)) / (PLAN_FRACTION + REPLAN_ABOVE) * 2
    assert replan("il-waypoints", cut, SIZES, rest, later, elapsed2, tight, estimate, Floors(), ITERATION) is None


def test_a_size_below_its_floor_is_kept():
    small = Sizes(1, 1, ITERATION, 8)
    assert shrink(small, PENDING + ["il-bicycle"], 0.0, Floors(ppo_steps=2 * ITERATION), ITERATION) == small


# ----------------------------------------------------------------------------------------- the stage loop


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


class Faked(Quickstart):
    """Each stage takes slow(stage) x its estimate at the sizes it was given, on the fake clock."""

    def __init__(self, cfg, clock: FakeClock, slow: dict[str, float], stop_at: str | None = None) -> None:
        def measure() -> Calibration:
            clock.now += 10.0
            return Calibration("cpu", **CALIBRATION_REFERENCE, ppo_envs=64, seconds=10.0)

        super().__init__(cfg, self.lines.append, measure=measure, clock=clock)
        self.fake, self.slow_by, self.stop_at, self.ran = clock, slow, stop_at, {}

    lines: ClassVar[list[str]] = []

    def execute(self, stage) -> None:
        if stage.name == self.stop_at:
            raise KeyboardInterrupt
        self.ran[stage.name] = self.given
        self.fake.now += self.slow_by.get(stage.name, 1.0) * self.estimates_now()[stage.name]


def _run(tmp_path, slow, budget=20.0, stop_at=None, clock=None):
    clock = clock or FakeClock()
    Faked.lines = []
    qs = Faked(QuickstartConfig(tmp_path / "qs", budget_minutes=budget), clock, slow, stop_at)
    qs.run()
    return qs, clock


def test_the_loop_at_the_planned_speed_runs_the_plan_unchanged(tmp_path):
    qs, _ = _run(tmp_path, {})
    assert qs.replans() == [] and not (qs.out / "replans.json").exists()
    assert all(z == first_sizes(qs.scale) for z in qs.ran.values())
    assert qs.elapsed() == pytest.approx(qs.plan.total_s)  # the fake stages took their estimates
    assert not any("re-plan after" in line for line in Faked.lines) and "0 re-plans" in Faked.lines[-1]


@pytest.mark.parametrize("from_stage", ["data", "il-bicycle", "ppo"])
def test_a_run_slowed_mid_way_re_plans_and_ends_inside_the_budget(tmp_path, from_stage):
    """From `from_stage` on every stage takes twice its estimate (that stage itself 1.5 times: slowed
    from its halfway point): without a re-plan the run ends far beyond the budget."""
    k = STAGE_NAMES.index(from_stage)
    slow = {n: 2.0 for n in STAGE_NAMES[k + 1 :]} | {from_stage: 1.5}
    qs, _ = _run(tmp_path, slow)
    budget = 20 * 60
    unplanned = qs.plan.calibration_s + sum(slow.get(n, 1.0) * qs.plan.estimates[n] for n in STAGE_NAMES)
    assert unplanned > budget * 1.1  # without a re-plan: 15-76 % past the budget
    assert qs.elapsed() <= budget, (qs.elapsed(), [r.line() for r in qs.replans()])
    made = qs.replans()
    # the first stage with sizes of its own after the slow one re-plans, after the stage just before it
    first = next(n for n in STAGE_NAMES[k + 1 :] if n in STAGE_SIZES)
    assert made and made[0].after == STAGE_NAMES[STAGE_NAMES.index(first) - 1]
    assert any(line.startswith("re-plan after") for line in Faked.lines)
    # a stage's sizes are fixed when it starts: what it ran with is what its start record says
    for name, z in qs.ran.items():
        assert qs.sizes_of(name) == replace(qs.sizes(), **{f: getattr(z, f) for f in STAGE_SIZES.get(name, ())})
    md = (qs.out / "stages" / "started" / "ppo.json").read_text()
    assert json.loads(md)["sizes"]["ppo_steps"] == qs.ran["ppo"].ppo_steps


def test_a_stage_slowed_alone_costs_less_than_a_lasting_slow_down(tmp_path):
    """IL-bicycle 1.5 times its estimate, the rest on time: the re-plan before IL-waypoints cuts, the
    one before PPO (IL-waypoints on time again) gives back, and the run ends inside the budget, nearer
    it. No re-plan before a stage without sizes of its own (embed, sample)."""
    qs, _ = _run(tmp_path, {"il-bicycle": 1.5})
    made = qs.replans()
    assert [r.after for r in made] == ["il-bicycle", "sample"]
    assert made[1].sizes.ppo_steps > made[0].sizes.ppo_steps  # given back
    assert made[1].sizes.ppo_steps <= first_sizes(qs.scale).ppo_steps
    assert 0.8 * 1200 < qs.elapsed() <= 1200


def test_a_resumed_run_keeps_the_sizes_of_its_started_stage(tmp_path):
    clock = FakeClock()
    slow = {n: 2.0 for n in STAGE_NAMES[2:]}
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, slow, stop_at="ppo", clock=clock)
    out = tmp_path / "qs"
    started = json.loads((out / "stages" / "started" / "ppo.json").read_text())["sizes"]
    before = json.loads((out / "replans.json").read_text())
    # il-waypoints took 3x longer than recorded: PPO resumes as started, and eval is re-planned after it
    record = out / "stages" / "il-waypoints.json"
    record.write_text(json.dumps({"seconds": 3 * json.loads(record.read_text())["seconds"]}))
    qs, _ = _run(tmp_path, slow, clock=clock)
    assert qs.ran["ppo"].ppo_steps == started["ppo_steps"]  # the interrupted stage resumes with its sizes
    after = json.loads((out / "replans.json").read_text())
    assert after[: len(before)] == before and len(after) == len(before) + 1
    assert after[-1]["after"] == "ppo" and after[-1]["sizes"]["ppo_steps"] == started["ppo_steps"]
    assert after[-1]["sizes"]["eval_scenarios"] < started["eval_scenarios"]
    assert any(line.startswith("as recorded: re-plan after") for line in Faked.lines)


def test_a_training_stage_gets_a_deadline_that_leaves_room_for_the_floors(tmp_path):
    qs, _ = _run(tmp_path, {})
    qs._spent_before, qs._t0 = 0.0, qs.clock()
    later = ["ppo", "eval", "render", "report"]
    floor = qs.floor_sizes(["il-waypoints", *later])
    est = quickstart_plan.estimates(qs.scale, qs.plan.speed, floor)
    seconds = qs._deadline_s("il-waypoints", later, 1.0)
    assert seconds == pytest.approx(0.97 * 1200 - sum(est[n] for n in later))
    assert floor.ppo_steps == 2 * ITERATION and floor.shifts == () and floor.il_waypoints_epochs == 1
    qs._spent_before = 1200.0  # over the budget already: the stage still gets 1.5 x its floor
    assert qs._deadline_s("il-waypoints", later, 2.0) == pytest.approx(1.5 * 2.0 * est["il-waypoints"])


def test_slow_stage_is_parsed_or_refused_in_one_line():
    assert parse_slow("il-bicycle:2") == ("il-bicycle", 2.0) and parse_slow(None) is None
    for bad in ("il:2", "ppo", "ppo:x", "ppo:0.5"):
        with pytest.raises(InputError, match="--slow-stage"):
            parse_slow(bad)


def test_a_slowed_stage_takes_factor_times_as_long_from_its_halfway_point(monkeypatch):
    slept = []
    monkeypatch.setattr(qs_module.time, "sleep", slept.append)
    times = iter([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    monkeypatch.setattr(qs_module.time, "perf_counter", lambda: next(times))
    tick = qs_module._Ticker(lambda line: None, "ppo", slow_by=2.0)  # its start: 0.0
    tick("x", 1, 4)  # 1.0: before the halfway point
    tick("x", 2, 4)  # 2.0: slept 1 x (2.0 - 1.0)
    assert slept == [1.0]


def test_a_smaller_evaluation_spreads_its_scenarios_over_every_family(tmp_path, monkeypatch):
    qs, _ = _run(tmp_path, {})
    families = ["grid"] * 96 + ["rural"] * 85 + ["roundabout"] * 67 + ["highway"] * 48 + ["tjunction"] * 48
    ids = [f"synth-val-{f}-{i:04d}" for i, f in enumerate(families)]  # the store's order: one family after another

    class Store:
        def __init__(self, root) -> None:
            pass

        def ids(self, split: str) -> list[str]:
            return ids

    monkeypatch.setattr("pipeline.store.loader.ScenarioStore", Store)
    qs_big = replace(qs.scale, val=len(ids))
    monkeypatch.setattr(Quickstart, "scale", property(lambda self: qs_big))
    assert qs.eval_subset(len(ids)) is None  # all of them: no subset
    path = qs.eval_subset(86)
    picked = json.loads(path.read_text())["ids"]
    assert len(picked) == len(set(picked)) == 86 and set(picked) <= set(ids)
    share = {f: sum(f"-{f}-" in i for i in picked) / 86 for f in set(families)}
    for f in set(families):  # each family in proportion, within one scenario
        assert abs(share[f] - families.count(f) / len(ids)) <= 1 / 86 + 1e-9, (f, share)
