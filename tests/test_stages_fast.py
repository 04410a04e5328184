"""Every stage end to end on the procedural store (no SUMO): the fast tier's check of the CLI shell,
the stage configs and the one-line errors. The synthetic-data versions of these tests are slow."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from cli import app
from model.checkpoint import load_model
from model.network import EasyChauffeur

runner = CliRunner()


def _ok(args):
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return res


@pytest.mark.slow  # seconds: left out of the quick tier
def test_eval_reference_planners_and_resume(procedural_store, tmp_path):
    out = tmp_path / "ev"
    base = ["eval", "--store", str(procedural_store), "--planners", "expert,idm", "--device", "cpu", "--out", str(out)]
    _ok(base)
    episodes = pq.read_table(out / "episodes.parquet").to_pylist()
    expert = [e for e in episodes if e["planner"] == "expert"]
    assert len(expert) == 6 and all(e["arrived"] and not e["collision"] and not e["offroad"] for e in expert)
    summary = json.loads((out / "summary.json").read_text())
    rows = summary["runs"]
    assert summary["protocol"] == "full-episode" and rows[0]["protocol"] == "full-episode"
    assert rows[0]["AR[95:75]"] == 100.0 and rows[0]["PR"] == 100.0 and rows[0]["AR90"] == 100.0
    assert rows[0]["dynamics"] == "delta" and rows[1]["dynamics"] == "bicycle"
    assert all(e["steps"] == 80 and e["intention"] and e["protocol"] == "full-episode" for e in episodes)
    by_class = [r for r in summary["by_intention"] if r["planner"] == "expert"]
    assert [r["intention"] for r in by_class[:2]] == ["all", "class mean"]
    assert sum(r["episodes"] for r in by_class[2:]) == 6
    assert "| intention |" in (out / "summary.md").read_text() and (out / "summary_intention.csv").is_file()
    before = (out / "runs").stat().st_mtime_ns, sorted(p.name for p in (out / "runs").iterdir())
    _ok(base)  # same arguments: resumes, nothing re-run
    assert sorted(p.name for p in (out / "runs").iterdir()) == before[1]
    res = runner.invoke(app, [*base[:-2], "--agents", "reactive", "--out", str(out)])
    assert res.exit_code == 2 and "different arguments" in res.output
    old = tmp_path / "old"
    _ok([*base[:-2], "--protocol", "end-at-arrival", "--out", str(old)])
    old_rows = json.loads((old / "summary.json").read_text())["runs"]
    assert old_rows[0]["AR"] == 100.0 and "AR[95:75]" not in old_rows[0]
    assert all(e["steps"] < 80 for e in pq.read_table(old / "episodes.parquet").to_pylist() if e["planner"] == "expert")
    res = runner.invoke(app, ["report", str(out), str(old)])
    assert res.exit_code == 2 and "different protocols" in res.stderr, res.output
    _ok(["report", str(out)])


@pytest.mark.slow  # seconds: left out of the quick tier
def test_constant_velocity_runs_under_both_dynamics(procedural_store, tmp_path):
    for dyn in ("bicycle", "delta"):
        _ok(["eval", "--store", str(procedural_store), "--planners", "constant-velocity", "--dynamics", dyn,
             "--device", "cpu", "--out", str(tmp_path / dyn)])  # fmt: skip
    a, b = (pq.read_table(tmp_path / d / "episodes.parquet") for d in ("bicycle", "delta"))
    assert a.column("scenario_id").to_pylist() == b.column("scenario_id").to_pylist()


@pytest.mark.slow  # seconds: left out of the quick tier
def test_sample_tokenise_train_and_evaluate_the_checkpoint(procedural_store, tmp_path):
    subset = tmp_path / "subset.json"
    _ok(["sample", "--store", str(procedural_store), "--k", "4", "--seed", "1", "--out", str(subset)])
    run = tmp_path / "run"
    args = ["train", "--store", str(procedural_store), "--subset", str(subset), "--dynamics", "delta", "--out",
            str(run), "--preset", "tiny", "--epochs", "2", "--batch-size", "64", "--val-limit", "2",
            "--device", "cpu"]  # fmt: skip
    res = _ok(args)
    assert "validation AR" in res.output
    model, _, config = load_model(run / "checkpoint")
    assert config["dynamics"] == "delta" and model.dynamics == "delta" and config["epoch"] == 2
    tokens = json.loads((run / "config.json").read_text())["token_manifest"]
    assert tokens["scenarios"] == 4 and tokens["subset"] == str(subset)
    res = _ok(["eval", "--store", str(procedural_store), "--planners", str(run / "checkpoint"), "--device", "cpu",
               "--out", str(tmp_path / "ev")])  # fmt: skip
    assert "| il-delta:run | delta |" in res.output
    torch.manual_seed(0)  # the run's initialisation: training moved the encoder, not the frozen PPO heads
    init = EasyChauffeur("tiny", "delta").state_dict()
    trained = model.state_dict()
    assert not torch.equal(init["encoder.query"], trained["encoder.query"])
    assert torch.equal(init["policy_head.0.weight"], trained["policy_head.0.weight"])


@pytest.mark.slow  # seconds: left out of the quick tier
def test_rollout_and_render_modes(procedural_store, tmp_path):
    res = _ok(["rollout", str(procedural_store), "--planner", "idm", "--out", str(tmp_path / "r.png"), "--dpi", "30"])
    assert (tmp_path / "r.png").is_file() and "arrived=" in res.output
    _ok(["render", "scenes", str(procedural_store), "--limit", "2", "--out", str(tmp_path / "scenes")])
    assert len(list((tmp_path / "scenes").glob("*.png"))) == 2
    _ok(["render", "grid", str(procedural_store), "--group", r"^(p)val", "--out", str(tmp_path / "grid.png")])
    assert (tmp_path / "grid.png").is_file()
    ev = tmp_path / "ev"
    _ok(["eval", "--store", str(procedural_store), "--planners", "constant-velocity", "--limit", "2", "--device", "cpu",
         "--out", str(ev)])  # fmt: skip
    _ok(["render", "episodes", str(ev), "--format", "png", "--out", str(tmp_path / "eps")])
    assert len(list((tmp_path / "eps").glob("*.png"))) == 2


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["bench", "ingest", "--workers", "1,x"], "--workers: expected comma-separated positive integers"),
        (["bench", "sim", "--agents", "log,ghosts"], "--agents: unknown value 'ghosts'"),
        (["eval", "--dynamics", "waypoints"], "Invalid value for '--dynamics'"),
        (["train", "--policy", "rl"], "No such command 'rl'"),
        (["train", "--policy", "ppo"], "--init is required"),
        (["train", "ppo", "--batch-size", "8"], "No such option: --batch-size"),
        (["train", "il", "--num-envs", "8"], "No such option: --num-envs"),
        (["eval", "--device", "tpu"], "Invalid value for '--device'"),
        (["eval", "--sweep", "--sweep-xy", "1,-2"], "--sweep-xy"),
        (["render", "scenes", "--no-such-flag"], "No such option"),
    ],
)
def test_bad_options_are_one_line_with_exit_2(args, needle):
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert needle in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "Traceback" not in res.output


@pytest.mark.slow  # seconds: left out of the quick tier
def test_reactive_evaluations_record_their_idm_conventions(procedural_store, tmp_path):
    base = ["eval", "--store", str(procedural_store), "--planners", "idm", "--agents", "reactive", "--limit", "2",
            "--device", "cpu"]  # fmt: skip
    following = {}
    for mode in ("waymax", "ecd"):
        _ok([*base, "--idm", mode, "--out", str(tmp_path / mode)])
        idm = json.loads((tmp_path / mode / "config.json").read_text())["idm"]
        following[mode] = (idm["control_set"], idm["gap_model"], idm["path_following"], idm["path_end"])
    assert following == {
        "waymax": ("waymax", "boxes", "tangent", "continue"),
        "ecd": ("valid", "bumper", "arc", "leave"),
    }
    res = runner.invoke(
        app, [*base, "--idm", "ecd", "--out", str(tmp_path / "waymax")]
    )  # other conventions, same folder
    assert res.exit_code == 2 and "different arguments" in res.output


@pytest.mark.slow  # seconds: left out of the quick tier
def test_an_interrupted_token_folder_resumes_by_any_path(procedural_store, tmp_path, monkeypatch):
    out = tmp_path / "tok"
    args = ["tokenise", "--split", "val", "--chunk", "2", "--device", "cpu", "--out", str(out)]
    _ok([*args, "--store", str(procedural_store)])
    whole = sorted(p.name for p in out.iterdir())
    (out / "manifest.json").unlink()  # as if killed before the last shard and the manifest
    (out / "part-00002.parquet").unlink()
    monkeypatch.chdir(procedural_store.parent)  # the same store by a relative path
    res = _ok([*args, "--store", procedural_store.name])
    assert "6 scenarios" in res.output and sorted(p.name for p in out.iterdir()) == whole


def test_eval_subset_keeps_only_the_manifests_scenarios(procedural_store, tmp_path):
    from pipeline.store.loader import ScenarioStore

    ids = ScenarioStore(procedural_store).ids("val")
    manifest = tmp_path / "subset.json"
    manifest.write_text(json.dumps({"ids": [ids[3], ids[1]]}))
    out = tmp_path / "ev"
    _ok(["eval", "--store", str(procedural_store), "--planners", "constant-velocity", "--subset", str(manifest),
         "--device", "cpu", "--out", str(out)])  # fmt: skip
    episodes = pq.read_table(out / "episodes.parquet").column("scenario_id").to_pylist()
    assert episodes == [ids[1], ids[3]]  # store order
    assert json.loads((out / "config.json").read_text())["subset"] == str(manifest)
    manifest.write_text(json.dumps({"ids": [ids[0], "no-such-scenario"]}))
    res = runner.invoke(app, ["eval", "--store", str(procedural_store), "--subset", str(manifest), "--device", "cpu",
                              "--out", str(tmp_path / "ev2")])  # fmt: skip
    assert res.exit_code == 2 and "1 scenario ids are not in split 'val'" in res.output, res.output
    assert not (tmp_path / "ev2").exists()


def test_train_il_and_train_ppo_each_list_only_their_own_options():
    """`ecd train il --help` and `ecd train ppo --help`: each trainer's options, the other's absent, and the
    defaults shown are the configs' own (pipeline/training/)."""
    from pipeline.training.il_config import ILConfig
    from pipeline.training.ppo_config import PPOConfig

    il = runner.invoke(app, ["train", "il", "--help"], env={"COLUMNS": "250"}).output
    ppo = runner.invoke(app, ["train", "ppo", "--help"], env={"COLUMNS": "250"}).output
    for name in ("--tokens", "--batch-size", "--lr-schedule", "--data", "--ego-token"):
        assert name in il and name not in ppo, name
    for name in ("--init", "--num-envs", "--clip", "--reward.w-speed", "--beta-param", "--train-agents"):
        assert name in ppo and name not in il, name
    assert f"[default: {ILConfig.lr}]" in il and f"[default: {PPOConfig.lr}]" in ppo
    assert f"[default: {PPOConfig.value_warmup}]" in ppo and "[default: -1.0]" in ppo
