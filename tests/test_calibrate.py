"""The quickstart's calibration and the plan it sizes: the sizes solve for the budget on the
measured machine (smaller on a slower one, bigger on a faster one, PPO's own saving spent on its
env-steps), the plan is recorded with its rates and reused on a re-run, progress lines are spaced
in time, and a calibration that fails says so in one line."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from typer.testing import CliRunner

from cli import app
from pipeline.util.input_error import InputError
from pipeline.workflows import calibrate as cal_module
from pipeline.workflows import quickstart as qs_module
from pipeline.workflows import quickstart_plan
from pipeline.workflows.calibrate import Calibration, CalibrationError, calibrate
from pipeline.workflows.costs import CALIBRATION_REFERENCE, Speed
from pipeline.workflows.quickstart import Quickstart, QuickstartConfig
from pipeline.workflows.quickstart_plan import plan_for_budget, scale_at, scale_for_budget
from pipeline.workflows.replan import PLAN_FRACTION

runner = CliRunner()


def measured(speed: float = 1.0, ppo: float | None = None, seconds: float = 15.0) -> Calibration:
    """A calibration of a machine `speed` times the reference one (PPO `ppo` times, when given)."""
    r = {k: v * speed for k, v in CALIBRATION_REFERENCE.items()}
    r["ppo_env_steps"] = CALIBRATION_REFERENCE["ppo_env_steps"] * (speed if ppo is None else ppo)
    return Calibration("cpu", **r, ppo_envs=64, seconds=seconds)


def test_the_reference_rates_give_the_reference_speed():
    assert Speed.measured(measured().rates()) == Speed()
    s = Speed.measured(measured(0.5, ppo=2.0).rates())
    assert (s.host, s.il, s.ppo, s.eval) == (0.5, 0.5, 2.0, 0.5)


@pytest.mark.parametrize("budget", [5.0, 20.0, 60.0])
def test_the_plan_fills_the_budget_on_a_slower_and_a_faster_machine(budget):
    ref, slow, fast = (plan_for_budget(budget, measured(x)) for x in (1.0, 0.5, 2.0))
    for plan in (ref, slow, fast):
        assert plan.total_s <= PLAN_FRACTION * budget * 60  # calibration included
        bigger = scale_at(plan.f * 1.05 + 0.01)  # a little more would not fit
        more = sum(quickstart_plan.estimates(bigger, plan.speed).values()) + plan.calibration_s
        assert more > PLAN_FRACTION * budget * 60
    for a, b in ((slow, ref), (ref, fast)):
        assert a.scale.train < b.scale.train and a.scale.k < b.scale.k and a.scale.ppo_steps < b.scale.ppo_steps
        assert a.scale.il_epochs <= b.scale.il_epochs and a.scale.val < b.scale.val
    assert ref.ppo_boost == slow.ppo_boost == fast.ppo_boost == 1.0
    # the slower machine's plan on the reference one would take about half its estimate
    assert slow.total_s == pytest.approx(sum(slow.estimates.values()) + 15.0)
    assert sum(quickstart_plan.estimates(slow.scale).values()) < 0.6 * sum(slow.estimates.values())


def test_a_faster_ppo_spends_its_saving_on_env_steps():
    even, quick_ppo = plan_for_budget(20, measured()), plan_for_budget(20, measured(ppo=2.0))
    assert quick_ppo.ppo_boost == 2.0
    # the other sizes stay (within what PPO's halved start-up frees)
    assert quick_ppo.scale.train == pytest.approx(even.scale.train, rel=0.02)
    assert quick_ppo.scale.k == pytest.approx(even.scale.k, rel=0.02) and quick_ppo.scale.il_epochs == 3
    assert quick_ppo.scale.ppo_steps == pytest.approx(2 * even.scale.ppo_steps, rel=0.03)
    assert quick_ppo.estimates["ppo"] == pytest.approx(even.estimates["ppo"], rel=0.03)
    slow_ppo = plan_for_budget(20, measured(ppo=0.5))  # slower: no boost below 1, every size shrinks alike
    assert slow_ppo.ppo_boost == 1.0 and slow_ppo.scale.train < even.scale.train
    assert slow_ppo.total_s <= PLAN_FRACTION * 20 * 60


def test_the_plan_is_a_function_of_the_budget_and_the_rates():
    cal = measured(0.8, ppo=1.3, seconds=17.2)
    a = plan_for_budget(12, cal)
    b = plan_for_budget(12, Calibration.from_dict(json.loads(json.dumps(cal.to_dict()))))
    assert a == b
    assert plan_for_budget(12, replace(cal, il_samples=cal.il_samples * 1.5)).scale != a.scale


def test_a_budget_below_the_floors_plans_the_floors_and_says_so():
    plan = plan_for_budget(0.5, measured())
    assert plan.scale == scale_at(0) == scale_for_budget(0.5)
    assert plan.total_s > 30 and any("more than the budget" in line for line in plan.lines())
    with pytest.raises(InputError, match="must be > 0"):
        plan_for_budget(0, measured())


def test_the_plan_is_printed_with_its_estimates():
    plan = plan_for_budget(20, measured(ppo=1.5))
    text = "\n".join(plan.lines())
    assert text.startswith("plan for 20 minutes: ") and "PPO env-steps x1.50" in text
    for stage in ("data", "store", "il-bicycle", "il-waypoints", "embed", "sample", "ppo", "eval", "render", "report"):
        assert f"  {stage} " in text, stage
    assert "estimate" in plan.lines()[-1] and "calibration 15s included" in plan.lines()[-1]


def test_the_plan_is_recorded_and_reused_on_a_rerun(tmp_path):
    out = tmp_path / "qs"
    calls: list[int] = []

    def once() -> Calibration:
        calls.append(1)
        return measured(0.7, ppo=1.1)

    lines: list[str] = []
    first = Quickstart(QuickstartConfig(out, budget_minutes=8), lines.append, measure=once)
    first.claim()
    record = json.loads((out / "quickstart.json").read_text())
    assert record["calibration"] == measured(0.7, ppo=1.1).to_dict()
    assert record["plan"]["total_s"] == round(first.plan.total_s, 1) and record["plan"]["fraction"] == PLAN_FRACTION
    assert record["scale"]["train"] == first.scale.train and calls == [1]
    assert any(line.startswith("calibration: 15s: ingest") for line in lines)

    def never() -> Calibration:
        raise AssertionError("measured again")

    lines.clear()
    again = Quickstart(QuickstartConfig(out, budget_minutes=8), lines.append, measure=never)
    again.claim()
    assert again.plan == first.plan and again.subset == first.subset
    assert any("as recorded in quickstart.json" in line for line in lines)
    other = Quickstart(QuickstartConfig(out, budget_minutes=9), lines.append, measure=never)
    with pytest.raises(InputError, match="another budget"):
        other.claim()


def test_a_folder_from_before_the_calibration_is_migrated_to_the_reference_machine(tmp_path):
    """An uncalibrated quickstart.json (before issue 27) is refused naming `ecd migrate`, which
    records the reference machine's rates at no cost: the sizes it ran with, speed 1 everywhere."""
    out = tmp_path / "old"
    out.mkdir()
    from dataclasses import asdict

    from pipeline.util.provenance import fingerprint

    record = {"budget_minutes": 5.0, "scale": asdict(scale_for_budget(5.0))}
    extra = {"fingerprint": fingerprint(record), "device": "cpu", "paths": {"out": str(out)}}
    (out / "quickstart.json").write_text(json.dumps(record | extra))
    qs = Quickstart(QuickstartConfig(out, budget_minutes=5.0), lambda line: None, measure=lambda: 1 / 0)
    with pytest.raises(InputError, match="run `ecd migrate"):
        qs.claim()
    assert runner.invoke(app, ["migrate", str(out)]).exit_code == 0
    qs = Quickstart(QuickstartConfig(out, budget_minutes=5.0), lambda line: None, measure=lambda: 1 / 0)
    qs.claim()
    assert qs.scale == scale_for_budget(5.0) and qs.plan.speed == Speed() and qs.plan.calibration_s == 0.0
    no_paths = tmp_path / "older"
    no_paths.mkdir()
    (no_paths / "quickstart.json").write_text(json.dumps(record | {"fingerprint": fingerprint(record)}))
    res = runner.invoke(app, ["migrate", str(no_paths)])
    assert res.exit_code == 2 and "cannot be migrated: start a new --out" in res.output


def test_an_occupied_folder_is_refused_before_measuring(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "file").write_text("")
    qs = Quickstart(QuickstartConfig(tmp_path / "x"), lambda line: None, measure=lambda: 1 / 0)
    with pytest.raises(InputError, match="does not hold an ecd quickstart"):
        qs.claim()


def test_progress_lines_are_spaced_in_time(monkeypatch):
    now = [0.0]
    monkeypatch.setattr(qs_module.time, "perf_counter", lambda: now[0])
    lines: list[str] = []
    tick = qs_module._Ticker(lines.append, "il-bicycle")
    for step in range(1, 101):  # a step every 0.5 s for 50 s
        now[0] = 0.5 * step
        tick("train il-bicycle (tiny) loss 0.1000", step, 100)
    assert len(lines) == 3  # at 15, 30, 45 s
    assert lines[0] == "    il-bicycle: train il-bicycle (tiny) loss 0.1000: 30/100 (30 %), 15s in"


def test_a_step_slowed_by_another_process_does_not_move_the_rate(monkeypatch):
    now = [10.0]
    monkeypatch.setattr(cal_module.time, "perf_counter", lambda: now[0])
    clock = cal_module._Clock()
    for t in (12.0, 12.5, 13.0, 17.0, 17.5):  # the step ending at 17 s waited 3.5 s for the CPU
        now[0] = t
        clock("step", 0, 0)
    assert clock.per_step("IL training") == 0.5
    single = cal_module._Clock()  # a machine so busy that one step used the time: that step and its start-up
    now[0] = 30.0
    single("step", 0, 0)
    assert single.per_step("PPO") == 30.0 - 17.5
    with pytest.raises(CalibrationError, match="no step"):
        cal_module._Clock().per_step("PPO")


def test_a_failed_measurement_is_one_line(monkeypatch, tmp_path):
    def broken(*args):
        raise RuntimeError("shapes differ\n(a long torch trace)")

    monkeypatch.setattr(cal_module, "_ingest", lambda root: (tmp_path, 50.0))
    monkeypatch.setattr(cal_module, "_il", broken)
    with pytest.raises(CalibrationError) as err:
        calibrate("cpu", 64)
    assert err.value.one_line() == "calibration (IL steps) failed: RuntimeError: shapes differ"

    def missing(*args):
        raise InputError("sumo: not found")

    monkeypatch.setattr(cal_module, "_ingest", missing)
    with pytest.raises(CalibrationError, match=r"^calibration \(ingest\) failed: sumo: not found$"):
        calibrate("cpu", 64)
    with pytest.raises(CalibrationError, match="not a positive number"):
        replace(measured(), eval_episodes=0.0).check()


def test_the_cli_reports_a_failed_calibration_in_one_line(monkeypatch, tmp_path):
    def failing(device, envs):
        raise CalibrationError("calibration (PPO iterations) failed: ValueError: bad")

    monkeypatch.setattr(qs_module, "calibrate", failing)
    res = runner.invoke(app, ["quickstart", "--out", str(tmp_path / "qs"), "--device", "cpu"])
    assert res.exit_code == 2
    errors = [line for line in res.output.splitlines() if line.startswith("error:")]
    assert errors == ["error: calibration (PPO iterations) failed: ValueError: bad"]
    assert not (tmp_path / "qs" / "quickstart.json").exists()


@pytest.mark.slow  # a real calibration: ~15 s on 2 cores
def test_a_real_calibration_measures_every_rate():
    c = calibrate("cpu", 64)
    c.check()
    assert c.ppo_envs == 64 and 0 < c.seconds < 120
    assert all(v == float(f"{v:.4g}") for v in c.rates().values())  # recorded as planned with


def test_a_folder_from_before_the_il_recipes_is_migrated_to_the_papers(tmp_path):
    """A quickstart.json whose scale has no il_recipe (made before issue 39) is refused naming `ecd
    migrate`, which records the paper's recipe (the one its IL runs were made with) under the same
    fingerprint; it then resumes with it. A new one gets path-clock-stop."""
    lines: list[str] = []
    new = Quickstart(QuickstartConfig(tmp_path / "new", budget_minutes=8), lines.append, measure=measured)
    new.claim()
    assert new.scale.il_recipe == "path-clock-stop"
    assert quickstart_plan.IL_RECIPES[new.scale.il_recipe].replays.count == 2
    record = json.loads((tmp_path / "new" / "quickstart.json").read_text())
    from pipeline.util.provenance import fingerprint

    del record["scale"]["il_recipe"]
    record["fingerprint"] = fingerprint({"budget_minutes": 8, "scale": record["scale"]})
    old = tmp_path / "old"
    old.mkdir()
    (old / "quickstart.json").write_text(json.dumps(record))
    with pytest.raises(InputError, match="run `ecd migrate"):
        Quickstart(QuickstartConfig(old, budget_minutes=8), lines.append, measure=lambda: 1 / 0).claim()
    res = runner.invoke(app, ["migrate", str(old)])
    assert res.exit_code == 0 and "scale.il_recipe: paper" in res.output, res.output
    assert json.loads((old / "quickstart.json").read_text())["fingerprint"] == record["fingerprint"]
    again = Quickstart(QuickstartConfig(old, budget_minutes=8), lines.append, measure=lambda: 1 / 0)
    again.claim()
    assert again.scale.il_recipe == "paper" and again.scale.train == new.scale.train
    # the paper's recipe costs IL less: no replays to tokenise and train on
    assert again.plan.estimates["il-bicycle"] < new.plan.estimates["il-bicycle"]
    assert runner.invoke(app, ["migrate", str(old)]).output.startswith("nothing to migrate")
