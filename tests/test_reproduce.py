"""`ecd reproduce`: the plan (steps, K capped at the data, resume, torchrun), its dry run, bad
options, and a whole trial run with a small --limit."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from cli import app
from pipeline.workflows.reproduce import ReproduceConfig, command, plan, write_configs

runner = CliRunner()


def _names(steps):
    return [s.name for s in steps]


def test_plan_covers_the_papers_experiments_and_caps_k(procedural_store, tmp_path):
    cfg = ReproduceConfig(procedural_store, tmp_path / "r", preset="tiny", ks=(4, 100), fractions=(0.5,))
    steps, notes = plan(cfg)
    names = _names(steps)
    assert names == [
        "il-bicycle", "il-waypoints", "subset-frac-0.5", "frac-0.5", "embed",
        "subset-sne-4", "ppo-sne-4", "subset-random-4", "ppo-random-4",
        "subset-sne-12", "ppo-sne-12", "subset-random-12", "ppo-random-12",
        "eval-log", "eval-reactive", "sweep", "report",
    ]  # fmt: skip
    assert any("K = 100 > 12" in n for n in notes)
    by = {s.name: s for s in steps}
    assert by["frac-0.5"].configs[1].subset is not None and by["subset-frac-0.5"].configs[0].k == 6  # half of 12
    assert by["frac-0.5"].argv == ("train", "il", "--config", str(tmp_path / "r" / "configs" / "frac-0.5.yaml"))
    assert by["ppo-sne-4"].argv[:2] == ("train", "ppo")
    assert by["subset-sne-4"].configs[0].embeddings == tmp_path / "r" / "emb-train"
    assert len(by["eval-reactive"].configs[0].planners) == 1 + 2 + 4  # IDM, both ILs, four PPO runs
    assert by["sweep"].configs[0].sweep


def test_training_resumes_and_goes_distributed(procedural_store, tmp_path):
    cfg = ReproduceConfig(procedural_store, tmp_path / "r", preset="tiny", gpus=4, device="cuda", ks=(4,))
    step = next(s for s in plan(cfg)[0] if s.name == "il-bicycle")
    argv = command(step, cfg, "ecd")
    assert argv[:3] == ["torchrun", "--standalone", "--nproc-per-node=4"] and "--resume" not in argv
    step.resume_marker.parent.mkdir(parents=True)
    step.resume_marker.write_bytes(b"")
    assert command(step, cfg, "ecd")[-1] == "--resume"
    evals = next(s for s in plan(cfg)[0] if s.name == "eval-log")
    assert command(evals, cfg, "ecd")[0] == "ecd"  # evaluation is one process


def test_dry_run_prints_the_plan_and_bad_options_are_one_line(procedural_store, tmp_path):
    res = runner.invoke(app, ["reproduce", "--store", str(procedural_store), "--preset", "tiny", "--dry-run",
                              "--device", "cpu", "--out", str(tmp_path / "r")])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "| ppo-sne-12 | to run |" in res.output and "estimated compute left" in res.output
    assert not (tmp_path / "r").exists()  # a dry run writes nothing
    res = runner.invoke(app, ["reproduce", "--store", str(procedural_store), "--gpus", "2", "--device", "cpu",
                              "--dry-run"])  # fmt: skip
    assert res.exit_code == 2 and res.output.startswith("error:") and "torchrun" in res.output
    res = runner.invoke(app, ["reproduce", "--store", str(procedural_store), "--fractions", "1.5", "--dry-run"])
    assert res.exit_code == 2 and "--fractions" in res.output


@pytest.mark.slow
def test_a_limited_run_completes_and_a_rerun_skips_everything(procedural_store, tmp_path):
    out = tmp_path / "r"
    args = ["reproduce", "--store", str(procedural_store), "--preset", "tiny", "--limit", "8", "--ks", "8",
            "--fractions", "0.5", "--device", "cpu", "--out", str(out)]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    steps = json.loads((out / "plan.json").read_text())["steps"]
    assert (out / "report-reactive.md").is_file() and (out / "sweep" / "sweep.png").is_file()
    summary = json.loads((out / "ppo-sne-8" / "summary.json").read_text())
    assert summary["stopped_early"] is False
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and f"0 steps run, {len(steps)} skipped" in res.output


class _Captured(Exception):
    """Raised by a stubbed stage: the CLI built these configuration objects from a step's argv."""

    def __init__(self, *configs) -> None:
        super().__init__()
        self.configs = configs


@pytest.mark.parametrize("limit", [None, 8])
def test_every_step_command_builds_the_steps_own_configs(procedural_store, tmp_path, monkeypatch, limit):
    """The plan is made of stage configurations; each step's command line (its config file), parsed by
    the real CLI, must give back exactly those objects (so no option is lost or mistyped on the way)."""
    from pipeline import embed, evaluate, report, sample, train_il, train_ppo

    def stub(*args, **kwargs):
        raise _Captured(*[a for a in args if hasattr(a, "__dataclass_fields__")])

    for stage in (embed, evaluate, report, sample, train_il, train_ppo):
        monkeypatch.setattr(stage, "run", stub)
    cfg = ReproduceConfig(procedural_store, tmp_path / "r", preset="tiny", ks=(4,), fractions=(0.5,), limit=limit)
    steps, _ = plan(cfg)
    assert len(steps) >= 13
    write_configs(steps)
    assert sum(s.config_file is not None for s in steps) == len(steps) - 1  # all but the report
    for step in steps:
        res = runner.invoke(app, list(step.argv))
        assert isinstance(res.exception, _Captured), (step.name, res.output)
        assert res.exception.configs == step.configs, step.name


def test_the_cost_model_takes_the_nearest_measured_rate_and_knows_what_it_never_measured():
    from pipeline.workflows import costs

    at_64 = costs.ppo_seconds("tiny", "cpu", 102_000, envs=64)
    assert at_64 == pytest.approx(costs.PPO_OVERHEAD_S + 100.0)  # 1,020 env-steps/s at 64 envs
    assert costs.ppo_seconds("tiny", "cpu", 190_000, envs=1000) == pytest.approx(costs.PPO_OVERHEAD_S + 100.0)
    assert costs.il_seconds("tiny", "cpu", 53, epochs=5, processes=2) == pytest.approx(
        costs.IL_OVERHEAD_S + 53 * 80 * 5 / (2_440 * 2)
    )
    # 2 corrective replays: three times the samples, and the replays' tokenising
    assert costs.il_seconds("tiny", "cpu", 53, epochs=5, processes=2, replays=2) == pytest.approx(
        costs.IL_OVERHEAD_S + 53 * 2 * costs.REPLAY_TOKENISE_S + 3 * 53 * 80 * 5 / (2_440 * 2)
    )
    assert costs.il_seconds("paper", "cuda", 100, epochs=1) is None and costs.fmt_duration(None) == "no measured rate"
    assert costs.fmt_duration(3 * 86400) == "3.0 days" and costs.fmt_duration(90) == "90 s"
