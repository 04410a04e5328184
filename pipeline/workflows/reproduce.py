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

Each step is one `ecd` command (training under `torchrun` with --gpus > 1), run in a subprocess
with its output in OUT/logs/STEP.log; a step whose result exists is skipped, a training step
interrupted earlier resumes (`--resume`). `--dry-run` prints the plan with each step's estimated
compute from the rates measured in docs/benchmarks.md; `--limit L` shrinks every step (L
training scenarios, L validation scenarios, one epoch, short PPO, the sweep grid's four corners)
for a trial of the whole plan.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.util.atomic import write_json_atomic
from pipeline.util.defaults import DEFAULT_SWEEP_XY, DEFAULT_SWEEP_YAW
from pipeline.util.errors import InputError

SAMPLES_PER_SCENARIO = 80  # IL samples (scenario-steps) per training scenario
# Rates of the reference machine (docs/benchmarks.md): (preset, device) -> per second
IL_SAMPLES_PER_S = {("tiny", "cpu"): 1_700, ("paper", "cpu"): 40}
PPO_STEPS_PER_S = {("tiny", "cpu"): 550, ("paper", "cpu"): 19}  # paper: the --limit trial (64 envs), docs/quickstart.md
EVAL_EPISODES_PER_S = {"cpu": 10}
EMBED_PER_S = {("tiny", "cpu"): 470, ("paper", "cpu"): 190}  # ecd bench sample
PPO_TOTAL_STEPS = {"tiny": 2_000_000, "paper": 16_000_000}  # the presets' budgets (model/network.py PRESETS)


@dataclass(frozen=True)
class Step:
    name: str
    argv: tuple[str, ...]  # the ecd command's arguments
    done: Path  # exists when the step has finished
    estimate_s: float | None  # None: no measured rate for this preset and device
    distributed: bool = False  # a training step (torchrun when --gpus > 1)
    resume_marker: Path | None = None  # exists when an interrupted run can be resumed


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


def _split_size(store: Path, split: str) -> int:
    from pipeline.store.loader import ScenarioStore

    return len(ScenarioStore(store).ids(split))


def _rate(table: dict, key) -> float | None:
    return table.get(key)


def plan(cfg: ReproduceConfig) -> tuple[list[Step], list[str]]:
    """The steps in order, and notes on what the plan changed (K beyond the data, the limit)."""
    cfg.validate()
    n_train, n_val = _split_size(cfg.store, "train"), _split_size(cfg.store, "val")
    notes: list[str] = []
    o, dev, p = cfg.out, cfg.device, cfg.preset
    store = ("--store", str(cfg.store), "--device", dev)
    il_rate = _rate(IL_SAMPLES_PER_S, (p, dev))
    ppo_rate = _rate(PPO_STEPS_PER_S, (p, dev))
    eval_rate = _rate(EVAL_EPISODES_PER_S, dev)
    scale = cfg.gpus

    def sample_step(name: str, method: str, k: int, subset: Path, est: float, emb: Path | None = None) -> Step:
        argv = ("sample", "--method", method, "--k", str(k), "--seed", str(cfg.seed), "--store", str(cfg.store),
                "--out", str(subset))  # fmt: skip
        return Step(name, argv + (("--embeddings", str(emb)) if method == "sne" else ()), subset, est)

    steps: list[Step] = []
    train_subset: tuple[str, ...] = ()
    n = n_train
    if cfg.limit is not None:
        n = min(n_train, cfg.limit)
        subset = o / "subsets" / f"limit-{n}.json"
        steps.append(sample_step(f"subset-limit-{n}", "random", n, subset, 1.0))
        train_subset = ("--subset", str(subset))
        notes.append(
            f"--limit {cfg.limit}: {n} training and {min(n_val, cfg.limit)} validation scenarios, one IL "
            "epoch, PPO of 4 iterations, the sweep grid's corners"
        )
    # a trial: one IL epoch, validated on the trial's validation scenarios only
    epochs = ("--epochs", "1", "--val-limit", str(min(n_val, cfg.limit))) if cfg.limit is not None else ()
    il_epochs = 1 if cfg.limit is not None else 5

    def il_step(name: str, dynamics: str, extra: tuple[str, ...], scenarios: int) -> Step:
        run = o / name
        samples = scenarios * SAMPLES_PER_SCENARIO * il_epochs
        est = samples / (il_rate * scale) if il_rate else None
        argv = (
            "train",
            "--policy",
            "il",
            "--dynamics",
            dynamics,
            "--preset",
            p,
            "--seed",
            str(cfg.seed),
            *store,
            *extra,
            *epochs,
            "--out",
            str(run),
        )
        return Step(name, argv, run / "summary.json", est, True, run / "checkpoint" / "trainer.pt")

    steps.append(il_step("il-bicycle", "bicycle", train_subset, n))
    steps.append(il_step("il-waypoints", "delta", train_subset, n))
    for f in cfg.fractions:
        k = max(1, round(f * n))
        subset = o / "subsets" / f"frac-{f:g}.json"
        steps.append(sample_step(f"subset-frac-{f:g}", "random", k, subset, 1.0))
        steps.append(il_step(f"frac-{f:g}", "delta", ("--subset", str(subset)), k))
    emb = o / "emb-train"
    embed_rate = _rate(EMBED_PER_S, (p, dev))
    steps.append(
        Step(
            "embed",
            (
                "embed",
                "--checkpoint",
                str(o / "il-bicycle" / "checkpoint"),
                *store,
                "--split",
                "train",
                "--out",
                str(emb),
            ),
            emb / "manifest.json",
            n_train / embed_rate if embed_rate else None,
        )
    )
    ks = []
    for k in cfg.ks:
        k_eff = min(k, n)
        if k_eff != k:
            notes.append(f"K = {k} > {n} training scenarios: K = {k_eff}")
        if k_eff not in ks:
            ks.append(k_eff)
    total = PPO_TOTAL_STEPS.get(p, PPO_TOTAL_STEPS["tiny"])
    ppo_extra: tuple[str, ...] = ()
    if cfg.limit is not None:
        total = 4 * 64 * 20
        ppo_extra = ("--num-envs", "64", "--val-limit", str(min(n_val, cfg.limit)))
    ppo_runs = []
    for k in ks:
        for method in ("sne", "random"):
            subset = o / "subsets" / f"{method}-{k}.json"
            steps.append(sample_step(f"subset-{method}-{k}", method, k, subset, 30.0 + k / 20, emb))
            run = o / f"ppo-{method}-{k}"
            ppo_runs.append(run)
            est = total / (ppo_rate * scale) if ppo_rate else None
            steps.append(
                Step(
                    f"ppo-{method}-{k}",
                    (
                        "train",
                        "--policy",
                        "ppo",
                        "--preset",
                        p,
                        "--init",
                        str(o / "il-bicycle" / "checkpoint"),
                        "--subset",
                        str(subset),
                        "--total-steps",
                        str(total),
                        "--seed",
                        str(cfg.seed),
                        *store,
                        *ppo_extra,
                        "--out",
                        str(run),
                    ),
                    run / "summary.json",
                    est,
                    True,
                    run / "config.json",
                )
            )
    planners = [
        "idm",
        *(str(o / r / "checkpoint") for r in ("il-bicycle", "il-waypoints")),
        *(str(r / "checkpoint") for r in ppo_runs),
    ]
    n_eval = min(n_val, cfg.limit) if cfg.limit is not None else n_val
    lim = ("--limit", str(cfg.limit)) if cfg.limit is not None else ()
    for agents in ("log", "reactive"):
        run = o / f"eval-{agents}"
        est = n_eval * len(planners) / eval_rate if eval_rate else None
        steps.append(
            Step(
                f"eval-{agents}",
                (
                    "eval",
                    *store,
                    "--split",
                    "val",
                    "--planner",
                    ",".join(planners),
                    "--agents",
                    agents,
                    *lim,
                    "--out",
                    str(run),
                ),
                run / "summary.json",
                est,
            )
        )
    sweep_planners = [planners[1], planners[2], str(o / f"ppo-sne-{ks[-1]}" / "checkpoint")]
    sweep = o / "sweep"
    # the paper's grid (5 max yaws x 6 max xy: 30 settings); a trial takes only its corners
    xy, yaw = DEFAULT_SWEEP_XY, DEFAULT_SWEEP_YAW
    grid: tuple[str, ...] = ()
    if cfg.limit is not None:
        xy, yaw = (min(xy), max(xy)), (min(yaw), max(yaw))
        grid = ("--sweep-xy", ",".join(f"{v:g}" for v in xy), "--sweep-yaw", ",".join(f"{v:g}" for v in yaw))
    settings = len(xy) * len(yaw)
    est = n_eval * len(sweep_planners) * settings / eval_rate if eval_rate else None
    steps.append(
        Step(
            "sweep",
            (
                "eval",
                *store,
                "--split",
                "val",
                "--planner",
                ",".join(sweep_planners),
                "--agents",
                "reactive",
                "--sweep",
                *grid,
                *lim,
                "--out",
                str(sweep),
            ),
            sweep / "summary.json",
            est,
        )
    )
    report = o / "report-reactive"
    steps.append(
        Step(
            "report",
            (
                "report",
                str(o / "eval-log"),
                str(o / "eval-reactive"),
                "--baseline",
                "il-bicycle:il-bicycle",
                "--out",
                str(report),
            ),
            report.with_suffix(".md"),
            1.0,
        )
    )
    return steps, notes


def command(step: Step, cfg: ReproduceConfig, ecd: str) -> list[str]:
    """The full command line of a step (torchrun for training on several GPUs; --resume when due)."""
    argv = list(step.argv)
    if step.resume_marker is not None and step.resume_marker.exists():
        argv.append("--resume")
    if step.distributed and cfg.gpus > 1:
        return ["torchrun", "--standalone", f"--nproc-per-node={cfg.gpus}", ecd, *argv]
    return [ecd, *argv]


def _fmt(seconds: float | None) -> str:
    if seconds is None:
        return "no measured rate"
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    if seconds < 2 * 86400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} days"


def describe(steps: list[Step], notes: list[str], cfg: ReproduceConfig, ecd: str) -> str:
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
        lines.append(f"| {s.name} | {state} | {_fmt(s.estimate_s)} | `{shlex.join(command(s, cfg, ecd))}` |")
    known = [s.estimate_s for s in steps if not s.done.exists() and s.estimate_s is not None]
    unknown = sum(1 for s in steps if not s.done.exists() and s.estimate_s is None)
    lines += [
        "",
        f"estimated compute left: {_fmt(sum(known))}"
        + (f" (+ {unknown} steps without a measured rate for {cfg.preset} on {cfg.device})" if unknown else "")
        + "; rates measured on the reference machine (docs/benchmarks.md, docs/quickstart.md)",
    ]
    return "\n".join(lines)


@dataclass
class Outcome:
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


def execute(cfg: ReproduceConfig, say=print) -> Outcome:
    steps, notes = plan(cfg)
    ecd = shutil.which("ecd") or str(Path(sys.executable).with_name("ecd"))
    cfg.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(
        cfg.out / "plan.json",
        {
            "config": {k: str(v) for k, v in vars(cfg).items()},
            "notes": notes,
            "steps": [{"name": s.name, "argv": list(s.argv)} for s in steps],
        },
    )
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
