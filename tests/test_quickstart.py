"""`ecd quickstart`: sizes from the budget, and a whole run at the smallest scale (its calibration
measured once) that is interrupted, resumed, finished, re-run (all skipped, nothing measured again)
and refused with another budget. The plan's sizing: tests/test_calibrate.py."""

from __future__ import annotations

import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cli import app
from pipeline.util.input_error import InputError
from pipeline.workflows import quickstart as qs_module
from pipeline.workflows.quickstart import Quickstart, QuickstartConfig
from pipeline.workflows.quickstart_plan import REFERENCE_MINUTES, scale_for_budget
from pipeline.workflows.quickstart_report import pick_examples

runner = CliRunner()


def test_sizes_follow_the_budget_with_floors():
    ref = scale_for_budget(REFERENCE_MINUTES)
    assert (ref.train, ref.val, ref.k, ref.ppo_steps) == (320, 80, 64, 102_400)
    double = scale_for_budget(2 * REFERENCE_MINUTES)
    assert (double.train, double.val, double.k, double.ppo_steps) == (640, 160, 128, 204_800)
    tiny = scale_for_budget(0.5)
    assert (tiny.train, tiny.val, tiny.k, tiny.ppo_steps) == (40, 10, 8, 2 * 64 * 20)
    assert (ref.il_epochs, double.il_epochs, tiny.il_epochs, scale_for_budget(10).il_epochs) == (3, 3, 2, 2)
    with pytest.raises(InputError):
        scale_for_budget(0)


def test_examples_are_a_telling_success_and_a_failure_of_the_planner(tmp_path):
    rows = [  # (scenario, planner, intention, arrived, offroad, collision)
        ("a", "ppo-bicycle:ppo", "stationary", True, False, False),  # arrives by standing still
        ("b", "ppo-bicycle:ppo", "straight", False, False, False),  # neither: runs out of time
        ("c", "il-bicycle:il-bicycle", "turning_left", True, False, False),  # another planner
        ("d", "ppo-bicycle:ppo", "straight", True, False, False),
        ("e", "ppo-bicycle:ppo", "turning_right", True, False, False),  # the success: a turn
        ("f", "ppo-bicycle:ppo", "straight", True, False, True),  # arrived, but collided: a failure
        ("g", "ppo-bicycle:ppo", "turning_left", False, True, False),  # the failure: a turn
    ]
    names = ("scenario_id", "planner", "intention", "arrived", "offroad", "collision")
    path = tmp_path / "episodes.parquet"
    pq.write_table(pa.table({n: [r[i] for r in rows] for i, n in enumerate(names)}), path)
    assert pick_examples(path, "ppo") == {"success": "e", "failure": "g"}
    assert pick_examples(path, "il-bicycle") == {"success": "c"}
    only_still = tmp_path / "still.parquet"
    pq.write_table(pa.table({n: [rows[0][i]] for i, n in enumerate(names)}), only_still)
    assert pick_examples(only_still, "ppo") == {"success": "a"}


@pytest.mark.slow
def test_quickstart_end_to_end_resumes_and_skips(tmp_path, monkeypatch):
    out = tmp_path / "qs"
    cfg = QuickstartConfig(out, budget_minutes=0.5, device="cpu")
    real = Quickstart._ppo

    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(qs_module.Quickstart, "_ppo", interrupted)
    lines: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        Quickstart(cfg, lines.append).run()
    assert (out / "stages" / "sample.json").is_file() and not (out / "stages" / "ppo.json").is_file()
    monkeypatch.setattr(qs_module.Quickstart, "_ppo", real)

    lines.clear()
    page = Quickstart(cfg, lines.append).run()
    assert any("[1/10] data: done earlier" in line for line in lines)
    assert any(line.startswith("[7/10] ppo: done in") for line in lines)
    html = page.read_text()
    assert html.count("data:image/png;base64,") >= 5  # shift figure, map, 3 curves (+ rollouts)
    md = (out / "report.md").read_text()
    for row in ("| IL-bicycle | log replay |", "| IL-bicycle | reactive |", "| PPO-bicycle (SNE subset) | reactive |",
                "| IDM | log replay |"):  # fmt: skip
        assert row in md, row
    # half a minute is below the floors here: the re-plan drops the shift settings and the report says so
    shifts = Quickstart(cfg, lines.append).sizes_of("eval").shifts
    if shifts:
        assert "| PPO-bicycle (SNE subset) | reactive, HEAVY shift |" in md
    else:
        assert "Left out to fit the budget: the LIGHT and HEAVY Ego-Shift evaluation" in md
        assert "re-plan after" in md and not (out / "eval" / "reactive-heavy").exists()
    assert "Smoke scale, not a benchmark" in md

    record = json.loads((out / "quickstart.json").read_text())
    assert record["calibration"]["il_samples"] > 0 and record["plan"]["total_s"] > 0  # measured once, recorded
    assert sum(line.startswith("calibration: measuring") for line in lines) == 0  # the resume did not measure
    assert lines[0].startswith("calibration: as recorded in quickstart.json")
    res = runner.invoke(app, ["quickstart", "--out", str(out), "--budget-minutes", "0.5", "--device", "cpu"])
    assert res.exit_code == 0, res.output
    assert res.output.count("skipped") == 10 and "report:" in res.output
    assert "calibration: as recorded" in res.output and "plan for 0.5 minutes: 40 training" in res.output
    res = runner.invoke(app, ["quickstart", "--out", str(out), "--budget-minutes", "2", "--device", "cpu"])
    assert res.exit_code == 2 and "another budget" in res.output
