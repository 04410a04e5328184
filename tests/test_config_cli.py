"""Config-first commands (pipeline/util/config_cli.py): each option declared once, as its field;
`--config FILE` (TOML, YAML, JSON) under the command line's options; a run's own record as a
config that re-runs it bit for bit; bad config files as one line, exit 2."""

from __future__ import annotations

import json
from dataclasses import fields, is_dataclass, replace
from pathlib import Path

import pytest
import torch
from typer.main import get_command
from typer.testing import CliRunner

from cli import app
from pipeline.episodes.eval_config import EvalConfig
from pipeline.store.embed_config import EmbedConfig
from pipeline.store.sample_config import SampleConfig, SneSettings
from pipeline.tokens.tokenise_config import TokeniseConfig
from pipeline.training.il_config import ILConfig, RunControl
from pipeline.training.ppo_config import PPOConfig, PPOControl
from pipeline.util.config_cli import knobs, write_config
from pipeline.util.replays import Replays
from sim.reward import RewardConfig

runner = CliRunner()
CLI = get_command(app)

# command path -> the configuration classes its function takes, in order
CONFIG_COMMANDS = {
    ("train", "ppo"): (PPOConfig, PPOControl),
    ("train", "il"): (ILConfig, RunControl),
    ("eval",): (EvalConfig,),
    ("tokenise",): (TokeniseConfig,),
    ("sample",): (SampleConfig,),
    ("embed",): (EmbedConfig,),
}
OWN_OPTIONS = {("eval",): {"--shard-index", "--num-shards"}, ("embed",): {"--shard-index", "--num-shards"}}


def _command(path):
    cmd = CLI
    for name in path:
        cmd = cmd.commands[name]
    return cmd


def _leaf_paths(cls, prefix=()):
    """Every option field of a configuration, nested dataclasses walked (independently of knobs())."""
    import typing

    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        if not f.metadata.get("option", True):
            continue
        kind = hints[f.name]
        if is_dataclass(kind):
            yield from _leaf_paths(kind, (*prefix, f.name))
        else:
            yield (*prefix, f.name)


@pytest.mark.parametrize("path", list(CONFIG_COMMANDS), ids=" ".join)
def test_every_field_is_one_option_named_as_the_field_and_nothing_else_is(path):
    cmd = _command(path)
    declared = [o for p in cmd.params for o in p.opts]
    assert len(declared) == len(set(declared)), "an option declared twice"
    want = {"--" + ".".join(part.replace("_", "-") for part in leaf) for cls in CONFIG_COMMANDS[path]
            for leaf in _leaf_paths(cls)}  # fmt: skip
    got = {o for o in declared if o not in ("--help", "--config")} - OWN_OPTIONS.get(path, set())
    assert got == want
    helps = {p.opts[0]: p.help for p in cmd.params}
    assert all(helps[o] for o in want), [o for o in want if not helps[o]]  # every option has its help


def _captured(monkeypatch, module, name="run"):
    seen = []
    monkeypatch.setattr(module, name, lambda *a, **k: seen.append([x for x in a if is_dataclass(x)]) or {})
    return seen


def _ppo_stub(monkeypatch):
    from pipeline import train_ppo as stage

    seen = _captured(monkeypatch, stage)
    monkeypatch.setattr(stage, "report", lambda out, summary: "")
    return seen


CONFIG_TEXTS = {
    ".toml": 'init = "ck"\nlr = 1e-4\nnum_envs = 32\n[reward]\nform = "carl"\nw_progress = 1\n',
    ".yaml": "init: ck\nlr: 1.0e-4\nnum_envs: 32\nreward:\n  form: carl\n  w_progress: 1\n",
    ".json": '{"init": "ck", "lr": 1e-4, "num_envs": 32, "reward.form": "carl", "reward": {"w_progress": 1}}',
}


@pytest.mark.parametrize("suffix", list(CONFIG_TEXTS))
def test_a_config_file_sits_between_the_defaults_and_the_command_line(monkeypatch, tmp_path, suffix):
    seen = _ppo_stub(monkeypatch)
    path = tmp_path / f"c{suffix}"
    path.write_text(CONFIG_TEXTS[suffix])
    res = runner.invoke(app, ["train", "ppo", "--config", str(path), "--num-envs", "8", "--device", "cpu"])
    assert res.exit_code == 0, res.output
    cfg, control = seen[0]
    assert control.init == Path("ck") and control.device == "cpu"
    assert cfg.lr == 1e-4 and cfg.num_envs == 8  # the file's, then the command line's
    assert cfg.reward == RewardConfig(form="carl", w_progress=1.0)
    assert isinstance(cfg.reward.w_progress, float)  # an integer in the file is the float field's value
    assert cfg.rollout_steps == PPOConfig().rollout_steps and cfg.total_steps == PPOConfig().total_steps
    again = runner.invoke(app, ["train", "ppo", "--init", "ck", "--preset", "fast", "--device", "cpu"])
    assert again.exit_code == 0 and seen[1][0].total_steps == 16_000_000  # no scale given: the preset's


def test_written_configs_read_back_as_the_same_objects(monkeypatch, tmp_path):
    """write_config (what `ecd reproduce` writes) and --config are inverse, for every config command,
    with values away from the defaults in nested tables, tuples, enums, paths and None."""
    from pipeline import embed, evaluate, sample, tokenise, train_il

    objects = {
        ("train", "ppo"): (
            PPOConfig.from_options({"preset": "fast", "lr": 1e-4, "init_std": (0.4, 0.01), "value_lr": None,
                                    "reward": RewardConfig(form="carl", w_offroad=-0.5, progress_form="levels")}),
            PPOControl(Path("s"), Path("o"), Path("ck"), subset=Path("k.json"), max_minutes=3.0),
        ),
        ("train", "il"): (
            ILConfig(dynamics="delta", weights=(1.0, 2.0, 3.0), dropout=0.2, data="stream", shuffle_buffer=6000),
            RunControl(Path("s"), Path("o"), layout="path-clock", replays=Replays(count=2, stop_decel=3.0)),
        ),
        ("eval",): (EvalConfig(Path("s"), Path("o"), planners=("idm", "expert"), sweep=True, sweep_xy=(0.0, 2.0),
                               sample=True, sample_std=(0.5, 0.005), reward="carl"),),
        ("tokenise",): (TokeniseConfig(Path("s"), dynamics="delta", ego_token=False, replays=Replays(count=1)),),
        ("sample",): (SampleConfig(Path("s"), Path("o.json"), "sne", 12, sne=SneSettings(perplexity=5.0)),),
        ("embed",): (EmbedConfig(Path("s"), Path("ck"), Path("o"), chunk=7),),
    }  # fmt: skip
    stages = {("train", "ppo"): None, ("train", "il"): train_il, ("eval",): evaluate, ("tokenise",): tokenise,
              ("sample",): sample, ("embed",): embed}  # fmt: skip
    for path, objs in objects.items():
        seen = _ppo_stub(monkeypatch) if stages[path] is None else _captured(monkeypatch, stages[path])
        for name in ("report", "report_line"):  # what the command prints after its stage ran
            if hasattr(stages[path], name):
                monkeypatch.setattr(stages[path], name, lambda *a, **k: "")
        if path == ("tokenise",):
            monkeypatch.setattr(
                tokenise, "run", lambda cfg, bars=None, _seen=seen: _seen.append([cfg]) or _FAKE_MANIFEST
            )
        file = write_config(tmp_path / f"{'-'.join(path)}.yaml", *objs)
        device = ["--device", "cpu"] if any(p.name == "device" for p in _command(path).params) else []
        res = runner.invoke(app, [*path, "--config", str(file), *device])
        assert res.exit_code == 0, (path, res.output)
        assert tuple(seen[-1]) == objs, path


_FAKE_MANIFEST = {"total_rows": 0, "scenarios": 0, "shards": []}


@pytest.mark.parametrize(
    ("text", "suffix", "needle"),
    [
        ("bogus = 1\n", ".toml", "unknown key 'bogus'"),
        ("[reward]\nshape = 1\n", ".toml", "unknown key 'reward.shape'"),
        ("num_envs = 'x'\n", ".toml", "num_envs = 'x' is not int"),
        ("norm_adv = 1\n", ".toml", "norm_adv = 1 is not bool"),
        ("critic = 'huge'\n", ".toml", "critic = 'huge' is not one of"),
        ("lr = [1\n", ".toml", "not valid TOML"),
        ("- a\n- b\n", ".yaml", "expected a table of options"),
        ("{", ".json", "not valid JSON"),
        ("lr = 1\n", ".ini", "expected a .toml, .yaml, .yml or .json file"),
    ],
)
def test_a_bad_config_file_is_one_line_naming_the_file_and_key(tmp_path, text, suffix, needle):
    path = tmp_path / f"bad{suffix}"
    path.write_text(text)
    res = runner.invoke(app, ["train", "ppo", "--init", "ck", "--config", str(path)])
    assert res.exit_code == 2 and needle in res.output and str(path) in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and "Traceback" not in res.output
    missing = runner.invoke(app, ["train", "ppo", "--config", str(tmp_path / "none.toml")])
    assert missing.exit_code == 2 and "no such file" in missing.output


def test_a_record_of_another_stage_is_refused(tmp_path):
    record = tmp_path / "config.json"
    record.write_text(json.dumps({"fingerprint": "x", "policy": "il", "config": {}, "code_version": {}}))
    res = runner.invoke(app, ["train", "ppo", "--config", str(record)])
    assert res.exit_code == 2 and "a record of ecd train il, not of ecd train ppo" in res.output
    res = runner.invoke(app, ["sample", "--config", str(record)])
    assert res.exit_code == 2 and "takes config files only" in res.output


def test_knobs_flatten_nested_configurations_with_dotted_names():
    names = {k.flag for k in knobs(PPOConfig, "cfg")}
    assert {"--reward.form", "--reward.w-progress", "--init-std", "--val-subset"} <= names
    assert "--reward" not in names and "--reward-weights" not in names
    assert {k.flag for k in knobs(RunControl, "c")} >= {"--replays.count", "--replays.stop-decel", "--layout"}


@pytest.mark.slow
def test_a_runs_own_config_json_re_runs_it_bit_for_bit(procedural_store, il_checkpoint, tmp_path):
    """`ecd train ppo --config RUN/config.json --out NEW` gives RUN's weights exactly; so does IL's;
    a command-line option on top of the record changes the run (--seed 1)."""
    first, again, other = tmp_path / "ppo", tmp_path / "again", tmp_path / "seed1"
    ppo = ["train", "ppo", "--store", str(procedural_store), "--init", str(il_checkpoint), "--num-envs", "6",
           "--rollout-steps", "8", "--minibatch-size", "16", "--total-steps", "96", "--value-warmup", "1",
           "--val-every", "0", "--reward.form", "carl", "--reward.w-progress", "1", "--device", "cpu"]  # fmt: skip
    assert runner.invoke(app, [*ppo, "--out", str(first)]).exit_code == 0
    record = first / "config.json"
    res = runner.invoke(app, ["train", "ppo", "--config", str(record), "--out", str(again), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["train", "ppo", "--config", str(record), "--seed", "1", "--out", str(other)])
    assert res.exit_code == 0, res.output
    weights = [torch.load(d / "checkpoint" / "model.pt", weights_only=True) for d in (first, again, other)]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    assert not all(torch.equal(weights[0][k], weights[2][k]) for k in weights[0])
    first_record, again_record = (json.loads((d / "config.json").read_text()) for d in (first, again))
    assert first_record["fingerprint"] == again_record["fingerprint"]
    assert json.loads((other / "config.json").read_text())["config"]["seed"] == 1

    il, il_again = tmp_path / "il", tmp_path / "il-again"
    base = ["train", "il", "--store", str(procedural_store), "--preset", "tiny", "--epochs", "1", "--batch-size",
            "64", "--val-every", "0", "--layout", "path-clock", "--device", "cpu"]  # fmt: skip
    assert runner.invoke(app, [*base, "--out", str(il)]).exit_code == 0
    res = runner.invoke(app, ["train", "il", "--config", str(il / "config.json"), "--out", str(il_again)])
    assert res.exit_code == 0, res.output
    a, b = (torch.load(d / "checkpoint" / "model.pt", weights_only=True) for d in (il, il_again))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_an_evaluations_record_reads_back_as_its_options(tmp_path):
    """The record `ecd eval` writes (EvalPlan.to_dict) gives back the options that made it."""
    from pipeline.episodes.eval_config import run_record_options
    from pipeline.evaluate import plan

    cfg = EvalConfig(Path("s"), Path("o"), planners=("idm", "expert"), dynamics="bicycle", agents="reactive",
                     shift="both", max_xy=2.0, max_yaw_deg=10.0, seed=3, limit=5, idm="ecd", reward="carl")  # fmt: skip
    record = {**plan(cfg).to_dict(), "batch": cfg.batch, "fingerprint": "x"}
    back = replace(EvalConfig(Path("s"), Path("o")), **_as_fields(run_record_options(record, tmp_path)))
    assert plan(back).to_dict() == plan(cfg).to_dict()


def _as_fields(options: dict) -> dict:
    out = dict(options)
    for key in ("planners", "sweep_xy", "sweep_yaw"):
        if key in out:
            out[key] = tuple(out[key])
    out["store"] = Path(out["store"])
    return out


ANCHOR = Path(__file__).resolve().parents[1] / "scripts" / "configs" / "anchor"
RESULTS = Path(__file__).resolve().parents[1] / "results" / "anchor"
ARMS = sorted(p.stem for p in ANCHOR.glob("*.toml") if p.stem not in ("common", "il"))


@pytest.mark.parametrize("arm", ARMS)
def test_the_experiment_configs_build_the_committed_runs(arm, monkeypatch):
    """scripts/ppo_anchor.sh runs each arm from common.toml and ARM.toml: together with the script's
    per-run options they give exactly the configuration its committed run recorded (seed 0)."""
    record = json.loads((RESULTS / f"{arm}-s0" / "config.json").read_text())
    seen = _ppo_stub(monkeypatch)
    extra = ["--bc-tokens", record["config"]["bc_tokens"]] if record["config"].get("bc_tokens") else []
    args = ["train", "ppo", "--config", str(ANCHOR / "common.toml"), "--config", str(ANCHOR / f"{arm}.toml"),
            "--init", record["init"], "--subset", record["subset"], "--seed", "0", "--total-steps", "2000000",
            "--device", "cpu", *extra]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert json.loads(json.dumps(seen[0][0].to_dict())) == record["config"], arm  # as the fingerprint reads it


def test_the_il_config_builds_the_committed_il_runs(monkeypatch):
    from pipeline import train_il as stage

    seen = _captured(monkeypatch, stage)
    monkeypatch.setattr(stage, "report", lambda *a, **k: "")
    for run, layout, epochs in (("il-s0", "path", 6), ("ilc-s0", "path-clock", 6), ("il1c-s0", "path-clock", 10)):
        record = json.loads((RESULTS / run / "config.json").read_text())
        args = ["train", "il", "--config", str(ANCHOR / "il.toml"), "--layout", layout, "--epochs", str(epochs),
                "--tokens", record["tokens"], "--seed", "0", "--device", "cpu"]  # fmt: skip
        assert runner.invoke(app, args).exit_code == 0
        assert json.loads(json.dumps(seen[-1][0].to_dict())) == record["config"], run
