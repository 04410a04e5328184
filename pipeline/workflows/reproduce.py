"""`ecd reproduce`: the experiments behind the paper's tables as one resumable plan of stage runs.

The plan (for a store with N training scenarios):

    il-bicycle, il-waypoints       IL in both action spaces on the whole training split
    frac-F                         IL-waypoints on a random fraction F of it (the data-fraction ablation)
    embed                          il-bicycle's latents of the training split
    subset-{sne,random}-K          K scenarios by SNE-Sampling and at random, K in --ks
    ppo-{sne,random}-K             PPO-bicycle from il-bicycle on each subset
    eval-log, eval-reactive        every trained planner and IDM on the validation split
    sweep                          the Ego-Shifting grid (reactive agents) for IL and the largest SNE PPO
    report                         one comparison table per agent setting

Each step is built as the configuration objects its stage runs on (the same classes the quickstart
hands to the stages in process: ILConfig, PPOConfig, EmbedConfig, SampleConfig, EvalConfig,
ReportConfig), written as the step's config file OUT/configs/STEP.yaml and run as
`ecd <stage> --config OUT/configs/STEP.yaml`, which builds exactly those objects (training under
`torchrun` with --gpus > 1), in a subprocess with its output in OUT/logs/STEP.log; a step whose
result exists is skipped, a training step interrupted earlier resumes (`--resume`). `--dry-run`
prints the plan with each step's estimated compute from the cost model the quickstart uses too
(pipeline/workflows/costs.py) and writes nothing; `--limit L` shrinks every step (L
training scenarios, L validation scenarios, one epoch, short PPO, the sweep grid's four corners)
for a trial of the whole plan.
"""

from __future__ import annotations

import shlex
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.embed import EmbedConfig
from pipeline.evaluate import EvalConfig
from pipeline.report import ReportConfig
from pipeline.store.loader import ScenarioStore
from pipeline.store.sample_config import SampleConfig
from pipeline.training.il_config import ILConfig, RunControl
from pipeline.training.ppo_config import PPOControl, preset_config
from pipeline.util.atomic import write_json_atomic
from pipeline.util.config_cli import config_document, write_config
from pipeline.util.defaults import DEFAULT_SWEEP_XY, DEFAULT_SWEEP_YAW
from pipeline.util.input_error import InputError
from pipeline.util.stage_choices import Method, ReportMode, Trainer
from pipeline.workflows import costs
from pipeline.workflows.commands import ecd_executable
from sim.choices import Agents, Dynamics

TRIAL_PPO_ENVS, TRIAL_PPO_ITERATIONS = 64, 4  # --limit: PPO of 4 iterations of 64 envs
SNE_POOL = 20_000  # `ecd sample --method sne`'s default pool: min(N, 20,000)


@dataclass(frozen=True)
class Step:
    name: str
    argv: tuple[str, ...]  # the ecd command's arguments
    done: Path  # exists when the step has finished
    estimate_s: float | None  # None: no measured rate for this preset and device
    distributed: bool = False  # a training step (torchrun when --gpus > 1)
    resume_marker: Path | None = None  # exists when an interrupted run can be resumed
    configs: tuple = ()  # the configuration objects the command builds (in the order of its parameters)
    config_file: Path | None = None  # where the step's config file goes (argv names it; `write_configs`)


def _config_step(name: str, words: tuple[str, ...], config_file: Path, configs: tuple, **step) -> Step:
    """A step run as `ecd WORDS --config FILE`, FILE holding `configs`."""
    return Step(name, (*words, "--config", str(config_file)), configs=configs, config_file=config_file, **step)


def write_configs(steps: list[Step]) -> None:
    """Write every step's config file (what its command line names)."""
    for s in steps:
        if s.config_file is not None:
            s.config_file.parent.mkdir(parents=True, exist_ok=True)
            write_config(s.config_file, *s.configs)


@dataclass(frozen=True)
class ReproduceConfig:
    store: Path
    out: Path = Path("runs/reproduce")
    preset: str = "paper"
    gpus: int = 1
    device: str = "cpu"
    limit: int | None = None
    seed: int = 0
    ks: tuple[int, ...] = (100, 400, 3150)
    fractions: tuple[float, ...] = (0.1, 0.25, 0.5)

    def validate(self) -> None:
        if self.gpus < 1:
            raise InputError(f"--gpus must be >= 1, got {self.gpus}")
        if self.gpus > 1 and self.device != "cuda":
            raise InputError("--gpus > 1 trains with torchrun on CUDA: pass --device cuda (or auto on a GPU machine)")
        if self.limit is not None and self.limit < 8:
            raise InputError(f"--limit must be >= 8 (a t-SNE map needs points), got {self.limit}")
        bad = [f for f in self.fractions if not 0 < f < 1]
        if bad:
            raise InputError(f"--fractions must lie in (0, 1), got {bad[0]}")


class _Planner:
    """The steps of one plan, each built from its stage's configuration objects."""

    def __init__(self, cfg: ReproduceConfig, n_train: int, n_val: int) -> None:
        self.cfg, self.o = cfg, cfg.out
        self.trial = cfg.limit is not None
        self.n = min(n_train, cfg.limit) if self.trial else n_train
        self.n_train = n_train
        self.n_eval = min(n_val, cfg.limit) if self.trial else n_val
        self.val_limit = self.n_eval if self.trial else None  # a trial validates on its own scenarios only

    def config_file(self, name: str) -> Path:
        return self.o / "configs" / f"{name}.yaml"

    def sample(self, name: str, method: Method, k: int, subset: Path, embeddings: Path | None = None) -> Step:
        c = self.cfg
        sc = SampleConfig(c.store, subset, method, k, seed=c.seed, embeddings=embeddings)
        pool = min(self.n_train, SNE_POOL)
        return _config_step(name, ("sample",), self.config_file(name), (sc,), done=subset,
                            estimate_s=costs.sample_seconds(method, pool))  # fmt: skip

    def il(self, name: str, dynamics: Dynamics, subset: Path | None, scenarios: int) -> Step:
        c, run = self.cfg, self.o / name
        il = ILConfig(dynamics=dynamics, preset=c.preset, epochs=1 if self.trial else ILConfig.epochs, seed=c.seed,
                      val_limit=self.val_limit)  # fmt: skip
        control = RunControl(c.store, run, subset=subset, device=c.device)
        est = costs.il_seconds(c.preset, c.device, scenarios, il.epochs, c.gpus)
        resume = run / "checkpoint" / "trainer.pt"
        return _config_step(name, ("train", "il"), self.config_file(name), (il, control), done=run / "summary.json",
                            estimate_s=est, distributed=True, resume_marker=resume)  # fmt: skip

    def embed(self, name: str, checkpoint: Path, out: Path) -> Step:
        c = self.cfg
        e = EmbedConfig(c.store, checkpoint, out, "train", device=c.device)
        est = costs.embed_seconds(c.preset, c.device, self.n_train)
        return _config_step(name, ("embed",), self.config_file(name), (e,), done=out / "manifest.json", estimate_s=est)

    def ppo(self, name: str, init: Path, subset: Path) -> Step:
        c, run = self.cfg, self.o / name
        trial = {"num_envs": TRIAL_PPO_ENVS, "val_limit": self.val_limit} if self.trial else {}
        base = preset_config(c.preset)
        total = TRIAL_PPO_ITERATIONS * TRIAL_PPO_ENVS * base.rollout_steps if self.trial else base.total_steps
        ppo = preset_config(c.preset, total_steps=total, seed=c.seed, **trial)
        control = PPOControl(c.store, run, init, subset, device=c.device)
        est = costs.ppo_seconds(c.preset, c.device, ppo.total_steps, ppo.num_envs, c.gpus)
        return _config_step(name, ("train", "ppo"), self.config_file(name), (ppo, control), done=run / "summary.json",
                            estimate_s=est, distributed=True, resume_marker=run / "config.json")  # fmt: skip

    def eval(self, name: str, planners: list[str], agents: Agents, sweep: bool = False) -> Step:
        c, out = self.cfg, self.o / name
        xy, yaw = DEFAULT_SWEEP_XY, DEFAULT_SWEEP_YAW
        if sweep and self.trial:  # the paper's grid (5 max yaws x 6 max xy); a trial takes only its corners
            xy, yaw = (min(xy), max(xy)), (min(yaw), max(yaw))
        e = EvalConfig(c.store, out, "val", tuple(planners), agents=agents, sweep=sweep, sweep_xy=xy, sweep_yaw=yaw,
                       limit=c.limit, device=c.device)  # fmt: skip
        episodes = self.n_eval * len(planners) * (len(xy) * len(yaw) if sweep else 1)
        return _config_step(name, ("eval",), self.config_file(name), (e,), done=out / "summary.json",
                            estimate_s=costs.eval_seconds(c.preset, c.device, episodes))  # fmt: skip

    def report(self, name: str, runs: tuple[Path, ...], baseline: str, out: Path) -> Step:
        r = ReportConfig(runs, ReportMode.COMPARE, Trainer.PPO, baseline=baseline, out=out)
        argv = ("report", *map(str, runs), "--baseline", baseline, "--out", str(out))
        return Step(name, argv, out.with_suffix(".md"), 1.0, configs=(r,))


def _ks(cfg: ReproduceConfig, n: int, notes: list[str]) -> list[int]:
    """The plan's K values: each capped at the training scenarios, duplicates dropped."""
    ks = []
    for k in cfg.ks:
        k_eff = min(k, n)
        if k_eff != k:
            notes.append(f"K = {k} > {n} training scenarios: K = {k_eff}")
        if k_eff not in ks:
            ks.append(k_eff)
    return ks


def plan(cfg: ReproduceConfig) -> tuple[list[Step], list[str]]:
    """The steps in order, and notes on what the plan changed (K beyond the data, the limit)."""
    cfg.validate()
    reader = ScenarioStore(cfg.store)
    p = _Planner(cfg, len(reader.ids("train")), len(reader.ids("val")))
    o, notes, steps = cfg.out, [], []
    train_subset = None
    if p.trial:
        train_subset = o / "subsets" / f"limit-{p.n}.json"
        steps.append(p.sample(f"subset-limit-{p.n}", Method.RANDOM, p.n, train_subset))
        notes.append(f"--limit {cfg.limit}: {p.n} training and {p.n_eval} validation scenarios, one IL epoch, PPO of "
                     f"{TRIAL_PPO_ITERATIONS} iterations, the sweep grid's corners")  # fmt: skip
    steps.append(p.il("il-bicycle", Dynamics.BICYCLE, train_subset, p.n))
    steps.append(p.il("il-waypoints", Dynamics.DELTA, train_subset, p.n))
    for f in cfg.fractions:  # the data-fraction ablation
        k = max(1, round(f * p.n))
        subset = o / "subsets" / f"frac-{f:g}.json"
        steps.append(p.sample(f"subset-frac-{f:g}", Method.RANDOM, k, subset))
        steps.append(p.il(f"frac-{f:g}", Dynamics.DELTA, subset, k))
    emb, init = o / "emb-train", o / "il-bicycle" / "checkpoint"
    steps.append(p.embed("embed", init, emb))
    ks = _ks(cfg, p.n, notes)
    ppo_runs = []
    for k in ks:
        for method in (Method.SNE, Method.RANDOM):
            subset = o / "subsets" / f"{method}-{k}.json"
            steps.append(p.sample(f"subset-{method}-{k}", method, k, subset, emb if method is Method.SNE else None))
            steps.append(p.ppo(f"ppo-{method}-{k}", init, subset))
            ppo_runs.append(o / f"ppo-{method}-{k}")
    ils = [str(o / r / "checkpoint") for r in ("il-bicycle", "il-waypoints")]
    planners = ["idm", *ils, *(str(r / "checkpoint") for r in ppo_runs)]
    for agents in (Agents.LOG, Agents.REACTIVE):
        steps.append(p.eval(f"eval-{agents}", planners, agents))
    steps.append(p.eval("sweep", [*ils, str(o / f"ppo-sne-{ks[-1]}" / "checkpoint")], Agents.REACTIVE, sweep=True))
    steps.append(p.report("report", (o / "eval-log", o / "eval-reactive"), "il-bicycle:il-bicycle",
                          o / "report-reactive"))  # fmt: skip
    return steps, notes


def command(step: Step, cfg: ReproduceConfig, ecd: str | None = None) -> list[str]:
    """The full command line of a step (torchrun for training on several GPUs; --resume when due)."""
    ecd = ecd or ecd_executable()
    argv = list(step.argv)
    if step.resume_marker is not None and step.resume_marker.exists():
        argv.append("--resume")
    if step.distributed and cfg.gpus > 1:
        return ["torchrun", "--standalone", f"--nproc-per-node={cfg.gpus}", ecd, *argv]
    return [ecd, *argv]


def describe(cfg: ReproduceConfig) -> str:
    """The plan as a table: each step's state, estimated compute and command line."""
    steps, notes = plan(cfg)
    ecd = ecd_executable()
    lines = [
        f"ecd reproduce: {len(steps)} steps into {cfg.out} (preset {cfg.preset}, device {cfg.device}, "
        f"{cfg.gpus} GPU{'s' if cfg.gpus > 1 else ''})",
        *[f"note: {n}" for n in notes],
        "",
        "| step | state | estimate | command |",
        "|---|---|---|---|",
    ]
    for s in steps:
        state = "done" if s.done.exists() else ("resumes" if s.resume_marker and s.resume_marker.exists() else "to run")
        estimate = costs.fmt_duration(s.estimate_s)
        lines.append(f"| {s.name} | {state} | {estimate} | `{shlex.join(command(s, cfg, ecd))}` |")
    known = [s.estimate_s for s in steps if not s.done.exists() and s.estimate_s is not None]
    unknown = sum(1 for s in steps if not s.done.exists() and s.estimate_s is None)
    lines += [
        "",
        f"estimated compute left: {costs.fmt_duration(sum(known))}"
        + (f" (+ {unknown} steps without a measured rate for {cfg.preset} on {cfg.device})" if unknown else "")
        + "; rates measured on the reference machine (pipeline/workflows/costs.py)",
    ]
    return "\n".join(lines)


@dataclass
class Outcome:
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


def execute(cfg: ReproduceConfig, say=print) -> Outcome:
    steps, notes = plan(cfg)
    ecd = ecd_executable()
    cfg.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(
        cfg.out / "plan.json",
        {
            "config": {k: str(v) for k, v in vars(cfg).items()},
            "notes": notes,
            "steps": [{"name": s.name, "argv": list(s.argv),
                       **({"config": config_document(*s.configs)} if s.config_file else {})} for s in steps],
        },
    )  # fmt: skip
    write_configs(steps)
    logs = cfg.out / "logs"
    logs.mkdir(exist_ok=True)
    outcome = Outcome()
    for i, s in enumerate(steps, 1):
        head = f"[{i}/{len(steps)}] {s.name}"
        if s.done.exists():
            say(f"{head}: done, skipped")
            outcome.skipped.append(s.name)
            continue
        argv = command(s, cfg, ecd)
        say(f"{head}: {shlex.join(argv)}")
        t0 = time.perf_counter()
        with open(logs / f"{s.name}.log", "ab") as log:
            rc = subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT).returncode
        if rc != 0 or not s.done.exists():
            raise InputError(f"step {s.name} failed (exit {rc}); see {logs / (s.name + '.log')}")
        say(f"{head}: done in {time.perf_counter() - t0:.0f} s")
        outcome.ran.append(s.name)
    return outcome
