"""`ecd quickstart`: the whole EasyChauffeur pipeline at smoke scale on generated data, as one
resumable command that ends in one report.

Stages, each with its outputs in OUT/<stage> (a re-run skips the finished ones, an interrupted
one resumes through the stage's own resume):

    data          ecd synth: WOMD-format TFRecords (the embedded default data's generator)
    store         ecd ingest: both splits into OUT/store
    il-bicycle    ecd train il --dynamics bicycle, `tiny`, the IL recipe (IL_RECIPES)
    il-waypoints  ecd train il --dynamics delta (the paper's waypoints), the same
    embed         ecd embed: il-bicycle's latents of the training split
    sample        ecd sample --method sne --k K
    ppo           ecd train ppo from il-bicycle on the K scenarios
    eval          ecd eval: expert, IDM, both IL planners and PPO with log replay and reactive
                  agents; the learned planners again under the LIGHT and HEAVY Ego-Shift
    render        one success and one failure of the PPO planner (reactive agents)
    report        OUT/report.md and the self-contained OUT/report.html

Sizes follow the time budget as measured on this machine (`plan_for_budget`): a calibration
(pipeline/workflows/calibrate.py, ~15 s) measures the rates of ingest, IL steps, PPO iterations and
closed-loop episodes here; they scale the reference cost model (pipeline/workflows/costs.py) per
kind of work, and the sizes (scenarios, K and env-steps in proportion, `scale_at`) are the largest
whose estimate, calibration included, fits PLAN_FRACTION of the budget. A PPO faster than the
machine's IL speed predicts spends its saving on env-steps. The plan is printed with its per-stage
estimates before any stage runs. OUT/quickstart.json records the budget, the measured rates, the
plan and the paths the stages are given; a re-run reuses them (nothing is measured again, the plan
does not change). Before each stage with sizes of its own (IL, PPO, eval) the stages not yet
started are re-planned from the pace of the finished ones (pipeline/workflows/replan.py), so that
the run ends inside the budget on a host whose speed moves: OUT/replans.json records each re-plan,
OUT/stages/started/<stage>.json the sizes a stage started with (a resume keeps them), and IL and PPO
get a time limit as a safety net. A finished stage writes OUT/stages/<stage>.json (its seconds, and
what it cut to keep its deadline) last, so it is skipped on the next run. Long stages print a
progress line every PROGRESS_EVERY_S seconds.

The stages are given absolute paths (the store, the checkpoints, the subset, the folders), so
what they record (an eval's store and planners, PPO's init and subset) names the same folders
from any working directory: `ecd render episodes OUT/eval/...` and `ecd report` work from
anywhere, and find the folders again after OUT was moved (pipeline/render.py `locate`). A folder of
an older ecd is refused with one line (`ecd migrate OUT` brings forward those it can,
pipeline/workflows/migrate.py).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from pipeline.util.atomic import write_json_atomic
from pipeline.util.input_error import InputError
from pipeline.util.progress import Progress
from pipeline.util.provenance import code_version, fingerprint
from pipeline.workflows import costs
from pipeline.workflows.calibrate import Calibration, calibrate
from pipeline.workflows.quickstart_plan import (
    IL_RECIPES,
    REFERENCE_MINUTES,
    ROLLOUT_STEPS,
    STAGE_NAMES,
    Plan,
    QuickScale,
    check_budget,
    estimates,
    first_sizes,
    fmt_s,
    plan_for_budget,
)
from pipeline.workflows.replan import (
    STAGE_SIZES,
    Floors,
    Replan,
    Sizes,
    pace,
    replan,
    shrink,
)
from sim.choices import Agents, Dynamics, ShiftMode

DEADLINE_AT = 0.97  # of the budget: IL and PPO stop there, less the floors of the stages after them
FLOOR_SLACK = 1.5  # a deadline leaves a stage at least this many times its floor's estimate (at the pace)
PROGRESS_EVERY_S = 15.0  # a long stage's progress line at most this often: with callbacks < 15 s apart, one every 30 s
SHIFTS = {"light": (1.0, 4.0), "heavy": (5.0, 20.0)}  # the paper's Ego-Shift settings: max xy [m], max yaw [deg]


def _another_quickstart(out: Path, old: dict) -> InputError:
    """The refusal of a folder whose quickstart.json (`old`) was made with another budget or scale."""
    return InputError(f"{out}: holds a quickstart with another budget or scale ({old.get('budget_minutes')} "
                      "minutes); choose another --out")  # fmt: skip


@dataclass(frozen=True)
class QuickstartConfig:
    out: Path = Path("runs/quickstart")
    budget_minutes: float = REFERENCE_MINUTES
    device: str = "cpu"
    workers: int = 2  # ecd synth and ingest processes
    slow: str | None = None  # "STAGE:FACTOR": that stage runs FACTOR times slower from its halfway point (a check)


def parse_slow(text: str | None) -> tuple[str, float] | None:
    """`--slow-stage STAGE:FACTOR` as (stage, factor); one line for anything else."""
    if text is None:
        return None
    name, _, factor = text.partition(":")
    try:
        value = float(factor)
    except ValueError:
        value = float("nan")
    if name not in STAGE_NAMES or not value >= 1:
        raise InputError(f"--slow-stage {text!r}: expected STAGE:FACTOR with a stage of {', '.join(STAGE_NAMES)} "
                         "and FACTOR >= 1")  # fmt: skip
    return name, value


@dataclass(frozen=True)
class Stage:
    name: str
    estimate_s: float  # the cost model's estimate on the reference machine
    run: Callable[[], None]


class _Ticker:
    """A running stage's progress callback: a line at most every PROGRESS_EVERY_S seconds (the
    stages call it per optimiser step, PPO iteration, episode batch, scenario). slow_by: from the
    stage's halfway point (done >= total / 2) each call first sleeps (slow_by - 1) times the time
    since the previous one, so the stage's second half takes slow_by times as long (`--slow-stage`,
    for checking the re-plan on a real run)."""

    def __init__(self, say: Callable[[str], None], stage: str, slow_by: float = 1.0) -> None:
        self.say, self.stage, self.slow_by = say, stage, slow_by
        self.start = self.last = self.previous = time.perf_counter()

    def __call__(self, label: str, done: int, total: int) -> None:
        now = time.perf_counter()
        if self.slow_by > 1 and total and done >= total / 2:
            time.sleep((self.slow_by - 1) * (now - self.previous))
            now = time.perf_counter()
        self.previous = now
        if now - self.last < PROGRESS_EVERY_S:
            return
        self.last = now
        share = f" ({100 * done / total:.0f} %)" if total else ""
        self.say(f"    {self.stage}: {label}: {done:,}/{total:,}{share}, {fmt_s(now - self.start)} in")


class Quickstart:
    """The stages of one quickstart directory and their execution."""

    def __init__(self, cfg: QuickstartConfig, say: Callable[[str], None] = print,
                 measure: Callable[[], Calibration] | None = None,
                 clock: Callable[[], float] = time.perf_counter) -> None:  # fmt: skip
        """measure: the calibration (default: `calibrate` on cfg's device); run only for a folder
        without a quickstart.json. clock: seconds (a test's fake one drives the re-plan)."""
        self.cfg, self.say, self.clock = cfg, say, clock
        self.slow = parse_slow(cfg.slow)
        self.measure = measure or (lambda: calibrate(cfg.device, QuickScale().ppo_envs))
        self.out = Path(cfg.out)
        self.out = self.out.resolve()
        self.store = self.out / "store"
        self.data = self.out / "data"
        self.calibration: Calibration | None = None
        self._plan: Plan | None = None
        self.tick: Progress | None = None  # the running stage's progress lines (None: silent)
        self.given: Sizes | None = None  # the running stage's sizes (`sizes_of`)
        self.deadline_at: float | None = None  # the clock reading by which the running stage should end
        self.cut: list[str] = []  # what the running stage left out to keep its deadline
        self.pace = 1.0  # measured / estimated seconds of the latest stages (replan.pace)
        self._t0, self._spent_before = 0.0, 0.0  # `elapsed`

    # ------------------------------------------------------------------ the plan
    @property
    def plan(self) -> Plan:
        """quickstart.json's plan, or (a new folder) one made from a calibration measured now."""
        if self._plan is None:
            self._plan = self._resolve_plan()
        return self._plan

    @property
    def scale(self) -> QuickScale:
        return self.plan.scale

    def _resolve_plan(self) -> Plan:
        budget = self.cfg.budget_minutes
        check_budget(budget)
        path = self.out / "quickstart.json"
        if path.is_file():
            old = json.loads(path.read_text())
            if old.get("budget_minutes") != budget:
                raise _another_quickstart(self.out, old)
            if "paths" not in old:
                raise InputError(f"{self.out}: a quickstart made before ecd recorded its paths (its stages' records "
                                 "hold paths relative to where it ran); start a new --out")  # fmt: skip
            if "il_recipe" not in old.get("scale", {}) or "calibration" not in old:
                raise InputError(f"{self.out}: a quickstart of an older ecd (no IL recipe or calibration record); "
                                 f"run `ecd migrate {self.out}` first")  # fmt: skip
            try:
                scale = QuickScale(**old["scale"])
            except (KeyError, TypeError):
                raise InputError(f"{path}: unreadable sizes ({old.get('scale')}); choose another --out") from None
            self.calibration = cal = Calibration.from_dict(old["calibration"])
            self.say(f"calibration: as recorded in quickstart.json ({fmt_s(cal.seconds)}): {cal.describe()}")
            speed = costs.Speed.measured(cal.rates())
            recorded = old.get("plan") or {}
            return Plan(budget, scale, estimates(scale, speed), speed, cal.seconds, recorded.get("f"),
                        recorded.get("ppo_boost", 1.0))  # fmt: skip
        if self.out.exists() and any(self.out.iterdir()):
            raise InputError(f"{self.out}: exists and does not hold an ecd quickstart; choose another --out")
        self.say(f"calibration: measuring this machine ({self.cfg.device}): ingest, IL steps, PPO iterations, "
                 "closed-loop episodes")  # fmt: skip
        self.calibration = cal = self.measure()
        self.say(f"calibration: {fmt_s(cal.seconds)}: {cal.describe()}")
        return plan_for_budget(budget, cal)

    # ------------------------------------------------------------------ sizes and re-plans
    def replans(self) -> list[Replan]:
        """OUT/replans.json: every re-plan of this folder, in order."""
        path = self.out / "replans.json"
        if not path.is_file():
            return []
        try:
            return [Replan.from_dict(d) for d in json.loads(path.read_text())]
        except (ValueError, TypeError, KeyError):
            raise InputError(f"{path}: unreadable re-plans; choose another --out") from None

    def sizes(self) -> Sizes:
        """What a stage starting now is given: the last re-plan's sizes, else the plan's."""
        made = self.replans()
        return made[-1].sizes if made else first_sizes(self.scale)

    def started(self, stage: str) -> dict | None:
        """OUT/stages/started/STAGE.json: the sizes a stage was started with (a resume keeps them)."""
        path = self.out / "stages" / "started" / f"{stage}.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def sizes_of(self, stage: str) -> Sizes:
        """The sizes `stage` runs (or ran) with: those it was started with, else the current ones
        (the fields it does not use are the current ones either way)."""
        now, record = self.sizes(), self.started(stage)
        if record is None:
            return now
        was = Sizes.from_dict(record["sizes"])
        return replace(now, **{f: getattr(was, f) for f in STAGE_SIZES.get(stage, ())})

    def estimates_now(self) -> dict[str, float]:
        """Each stage's estimate on this machine at the sizes it runs (or ran) with."""
        est = {}
        for name in STAGE_NAMES:
            est[name] = estimates(self.scale, self.plan.speed, self.sizes_of(name))[name]
        return est

    @property
    def iteration(self) -> int:
        """PPO's env-steps per iteration."""
        return self.scale.ppo_envs * ROLLOUT_STEPS

    def floors(self) -> Floors:
        return Floors(ppo_steps=2 * self.iteration)

    def _minutes_left(self) -> float | None:
        """The running stage's time limit (`--max-minutes` of IL and PPO), from its deadline."""
        return None if self.deadline_at is None else (self.deadline_at - self.clock()) / 60

    # ------------------------------------------------------------------ paths
    def run_dir(self, name: str) -> Path:
        return self.out / name

    @property
    def subset(self) -> Path:
        return self.out / "sample" / f"sne-{self.scale.k}.json"

    def eval_dir(self, setting: str) -> Path:
        return self.out / "eval" / setting

    # ------------------------------------------------------------------ stages
    def stages(self) -> list[Stage]:
        est = self.plan.estimates
        steps = [
            ("data", self._data), ("store", self._store), ("il-bicycle", lambda: self._il(Dynamics.BICYCLE)),
            ("il-waypoints", lambda: self._il(Dynamics.DELTA)), ("embed", self._embed), ("sample", self._sample),
            ("ppo", self._ppo), ("eval", self._eval), ("render", self._render), ("report", self._report),
        ]  # fmt: skip
        return [Stage(name, est[name], fn) for name, fn in steps]

    def _data(self) -> None:
        from pipeline.synth.generate import SynthConfig, synth, synth_is_current

        cfg = SynthConfig(out=self.data, train=self.scale.train, val=self.scale.val, seed=self.scale.seed)
        if not synth_is_current(cfg):
            synth(cfg, workers=self.cfg.workers, progress=self.tick)

    def _store(self) -> None:
        from pipeline.store.ingest_jobs import IngestConfig
        from pipeline.store.ingest_jobs import run as ingest

        for split in ("train", "val"):
            tick = (lambda done, total, _s=split: self.tick(f"ingest {_s}", done, total)) if self.tick else None
            ingest(IngestConfig(sources=(str(self.data / f"{split}.tfrecord"),), out=self.store, split=split),
                   workers=self.cfg.workers, progress=tick)  # fmt: skip

    def _il(self, dynamics: Dynamics) -> None:
        from pipeline import train_il
        from pipeline.training.il_config import ILConfig, RunControl

        name = "il-bicycle" if dynamics is Dynamics.BICYCLE else "il-waypoints"
        out = self.run_dir(name)
        z = self.given or self.sizes_of(name)
        epochs = z.il_bicycle_epochs if dynamics is Dynamics.BICYCLE else z.il_waypoints_epochs
        # validations as often per epoch as the plan had them, so that the stage's cost shrinks with its epochs
        cfg = ILConfig(dynamics, "tiny", lr=5e-4, lr_schedule="cosine", epochs=epochs, batch_size=128,
                                seed=self.scale.seed, val_every=max(1, self.scale.il_epochs // 5))  # fmt: skip
        recipe = IL_RECIPES[self.scale.il_recipe]
        control = RunControl(self.store, out, resume=(out / "checkpoint" / "trainer.pt").is_file(),
                             device=self.cfg.device, max_minutes=self._minutes_left(), layout=recipe.layout,
                             replays=recipe.replays)  # fmt: skip
        summary = train_il.run(cfg, control, self.tick)
        if summary.get("stopped_early"):
            self.cut.append(f"stopped at its deadline after {summary['steps']:,} optimiser steps")

    def _embed(self) -> None:
        from pipeline import embed

        embed.run(embed.EmbedConfig(self.store, self.run_dir("il-bicycle") / "checkpoint", self.run_dir("embed"),
                                    "train", device=self.cfg.device), self.tick)  # fmt: skip

    def _sample(self) -> None:
        from pipeline import sample
        from pipeline.util.stage_choices import Method

        cfg = sample.SampleConfig(self.store, self.subset, Method.SNE, self.scale.k, "train", self.scale.seed,
                                  self.run_dir("embed"))  # fmt: skip
        sample.run(cfg)

    def _ppo(self) -> None:
        from pipeline import train_ppo
        from pipeline.training.ppo_config import PPOControl, preset_config

        out = self.run_dir("ppo")
        steps = (self.given or self.sizes_of("ppo")).ppo_steps
        every = max(1, self.scale.ppo_steps // self.iteration // 8)  # the plan's, as IL's
        cfg = preset_config("tiny", num_envs=self.scale.ppo_envs, total_steps=steps, seed=self.scale.seed,
                            val_every=every, checkpoint_every=every)  # fmt: skip
        control = PPOControl(self.store, out, self.run_dir("il-bicycle") / "checkpoint", self.subset,
                             resume=(out / "config.json").is_file(), device=self.cfg.device,
                             max_minutes=self._minutes_left())  # fmt: skip
        summary = train_ppo.run(cfg, control, self.tick)
        if summary.get("stopped_early"):
            self.cut.append(f"stopped at its deadline after {summary['env_steps']:,} env-steps")

    def planners(self) -> dict[str, str]:
        """Name in the report -> what `ecd eval --planners` takes."""
        return {"expert": "expert", "idm": "idm", "il-bicycle": str(self.run_dir("il-bicycle") / "checkpoint"),
                "il-waypoints": str(self.run_dir("il-waypoints") / "checkpoint"),
                "ppo": str(self.run_dir("ppo") / "checkpoint")}  # fmt: skip

    def settings(self) -> dict[str, tuple[Agents, ShiftMode, float, float, tuple[str, ...]]]:
        """Evaluation folder -> (agents, shift mode, max xy, max yaw, planners)."""
        every, learned = tuple(self.planners()), ("il-bicycle", "il-waypoints", "ppo")
        out = {"log": (Agents.LOG, ShiftMode.NONE, 0.0, 0.0, every),
               "reactive": (Agents.REACTIVE, ShiftMode.NONE, 0.0, 0.0, every)}  # fmt: skip
        for name, (xy, yaw) in SHIFTS.items():
            out[f"reactive-{name}"] = (Agents.REACTIVE, ShiftMode.BOTH, xy, yaw, learned)
        return out

    def eval_subset(self, scenarios: int) -> Path | None:
        """OUT/eval/val-N.json: N validation scenarios spread evenly over the split's order (which
        holds each network family together, so its first N would be a few families), or None for
        all of them. Written once; an interrupted eval resumes on the same file."""
        from pipeline.store.loader import ScenarioStore

        if scenarios >= self.scale.val:
            return None
        path = self.out / "eval" / f"val-{scenarios}.json"
        if not path.is_file():
            ids = ScenarioStore(self.store).ids("val")
            pick = [ids[i * len(ids) // scenarios] for i in range(min(scenarios, len(ids)))]
            write_json_atomic(path, {"ids": pick, "of": len(ids), "note": "every len/N-th validation scenario"})
        return path

    def _eval(self) -> None:
        """Every setting of `settings()` the sizes keep, on eval_scenarios validation scenarios
        (`eval_subset`); a shift setting that would end past the stage's deadline is left out."""
        from pipeline import evaluate

        planners = self.planners()
        z = self.given or self.sizes_of("eval")
        subset = self.eval_subset(z.eval_scenarios)
        one = costs.eval_seconds("tiny", "cpu", 1) / self.plan.speed.eval  # an episode, as `_estimates` counts it
        for folder, (agents, shift, xy, yaw, names) in self.settings().items():
            level = folder.split("-", 1)[1] if "-" in folder else None
            if level is not None and level not in z.shifts:
                continue
            need = self.pace * one * z.eval_scenarios * len(names)
            if level is not None and self.deadline_at is not None and self.clock() + need > self.deadline_at:
                self.cut.append(f"left out the {level.upper()} shift to keep its deadline")
                continue
            cfg = evaluate.EvalConfig(self.store, self.eval_dir(folder), "val", tuple(planners[n] for n in names),
                                      agents=agents, shift=shift, max_xy=xy or 1.0, max_yaw_deg=yaw or 4.0,
                                      subset=subset, device=self.cfg.device)  # fmt: skip
            evaluate.run(cfg, self.tick)

    def _render(self) -> None:
        from pipeline.workflows.quickstart_report import render_examples

        render_examples(self, self.out / "render")

    def _report(self) -> None:
        from pipeline.workflows.quickstart_report import write_report

        write_report(self)

    def paths(self) -> dict:
        """What quickstart.json records of the paths the stages are given (not fingerprinted)."""
        return {"out": str(self.out), "data": str(self.data), "store": str(self.store), "subset": str(self.subset),
                "checkpoints": {k: v for k, v in self.planners().items() if k not in ("expert", "idm")}}  # fmt: skip

    # ------------------------------------------------------------------ execution
    def claim(self) -> None:
        """Record the resolved configuration (the plan and the rates it was made from); refuse a
        folder made with another one."""
        plan = self.plan  # a new folder: calibrated now, refused if it holds anything else
        record = {"budget_minutes": self.cfg.budget_minutes, "scale": plan.scale.to_dict()}
        key = fingerprint(record)
        path = self.out / "quickstart.json"
        if path.is_file():
            old = json.loads(path.read_text())
            if old.get("fingerprint") != key:
                raise _another_quickstart(self.out, old)
            return
        self.out.mkdir(parents=True, exist_ok=True)
        extra = {"fingerprint": key, "device": self.cfg.device, "code_version": code_version(), "paths": self.paths()}
        if self.calibration is not None:
            extra |= {"calibration": self.calibration.to_dict(), "plan": plan.to_dict()}
        write_json_atomic(path, record | extra)

    def done(self, stage: str) -> dict | None:
        path = self.out / "stages" / f"{stage}.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def elapsed(self) -> float:
        """Seconds spent on this folder's pipeline: the calibration, the stages finished by earlier
        invocations, and this invocation's time so far."""
        return self._spent_before + (self.clock() - self._t0)

    def _finished(self) -> list[tuple[str, float, float]]:
        """(stage, seconds, estimate at its sizes) of the finished stages, in pipeline order."""
        est = self.estimates_now()
        return [(n, float(d["seconds"]), est[n]) for n in STAGE_NAMES if (d := self.done(n)) is not None]

    def _pending(self, stages: list[Stage]) -> list[str]:
        return [st.name for st in stages if self.done(st.name) is None and self.started(st.name) is None]

    def _record_replan(self, r: Replan) -> None:
        write_json_atomic(self.out / "replans.json", [x.to_dict() for x in [*self.replans(), r]])

    def _estimate_of(self) -> Callable[[Sizes], dict[str, float]]:
        return lambda z: estimates(self.scale, self.plan.speed, z)

    def floor_sizes(self, stages: list[str]) -> Sizes:
        """The current sizes with those of `stages` at their floors and no shift settings."""
        z = shrink(self.sizes(), stages, 0.0, self.floors(), self.iteration)
        return replace(z, shifts=()) if "eval" in stages else z

    def _deadline_s(self, stage: str, later: list[str], rate: float) -> float:
        """Seconds from now that `stage` may take: until DEADLINE_AT of the budget, less the later
        stages at their floors (at the current pace), but at least FLOOR_SLACK times its own floor:
        a safety net for a stage slowed while it runs, not a cut below what the re-plan gave it."""
        est = estimates(self.scale, self.plan.speed, self.floor_sizes([stage, *later]))
        left = DEADLINE_AT * self.cfg.budget_minutes * 60 - self.elapsed() - rate * sum(est[n] for n in later)
        return max(left, FLOOR_SLACK * rate * est[stage])

    def _before_stage(self, stage: Stage, stages: list[Stage]) -> str:
        """Before a stage with sizes of its own (IL, PPO, eval): re-plan the stages not yet started
        (recorded in replans.json). Then fix this stage's sizes (stages/started/STAGE.json, which a
        resume keeps) and its deadline; returns a note for its line when the run is behind so far
        that not even the floors fit."""
        finished = self._finished()
        self.pace = pace(finished)
        behind = False
        # A re-plan only before a stage whose sizes it sets: the sizes matter from there, and a short stage
        # between (store, embed, sample) would otherwise flip the plan back and forth on its noise
        if self.started(stage.name) is None and stage.name in STAGE_SIZES:
            r = replan(finished[-1][0] if finished else "calibration", self.sizes(), first_sizes(self.scale),
                       self._pending(stages), finished, self.elapsed(), self.cfg.budget_minutes * 60,
                       self._estimate_of(), self.floors(), self.iteration)  # fmt: skip
            if r is not None and r.sizes != r.before:
                self._record_replan(r)
                self.say(r.line())
            behind = r is not None and not r.fits
        if self.started(stage.name) is None:
            write_json_atomic(self.out / "stages" / "started" / f"{stage.name}.json", {"sizes": self.sizes().to_dict()})
        self.given = self.sizes_of(stage.name)
        self.cut = []
        self.deadline_at = None
        if stage.name in STAGE_SIZES:
            later = [n for n in STAGE_NAMES[STAGE_NAMES.index(stage.name) + 1 :] if self.done(n) is None]
            self.deadline_at = self.clock() + self._deadline_s(stage.name, later, self.pace)
        if not behind:
            return ""
        floor = self.floor_sizes([stage.name])
        if all(getattr(self.given, f) == getattr(floor, f) for f in STAGE_SIZES[stage.name]):
            return "; behind the plan and at its floor: cannot shrink further"
        return "; behind the plan: the stages after it at their floors"

    def run(self) -> Path:
        self._t0 = self.clock()  # the calibration counts against the budget too
        fresh = not (self.out / "quickstart.json").is_file()
        self.claim()
        self._spent_before = (0.0 if fresh else self.plan.calibration_s) + sum(s for _, s, _ in self._finished())
        for line in self.plan.lines():
            self.say(line)
        for r in self.replans():
            self.say(f"as recorded: {r.line()}")
        stages = self.stages()
        for i, stage in enumerate(stages, 1):
            head = f"[{i}/{len(stages)}] {stage.name}"
            if (prior := self.done(stage.name)) is not None:
                self.say(f"{head}: done earlier ({fmt_s(prior['seconds'])}), skipped")
                continue
            note = self._before_stage(stage, stages)
            est = self.estimates_now()
            left = self.pace * sum(est[n] for n in STAGE_NAMES[i - 1 :])
            self.say(f"{head}: running (elapsed {fmt_s(self.elapsed())}, about {fmt_s(left)} left{note})")
            start = self.clock()
            slow_by = self.slow[1] if self.slow and self.slow[0] == stage.name else 1.0
            self.tick = _Ticker(self.say, stage.name, slow_by)
            try:
                self.execute(stage)
            finally:
                self.tick = None
            seconds = self.clock() - start
            record = {"seconds": round(seconds, 2)} | ({"cut": self.cut} if self.cut else {})
            write_json_atomic(self.out / "stages" / f"{stage.name}.json", record)
            self.say(f"{head}: done in {fmt_s(seconds)}" + "".join(f"; {c}" for c in self.cut))
        self.given = None
        self.say(f"quickstart finished: {fmt_s(self.elapsed())} with the calibration (plan "
                 f"{fmt_s(self.plan.total_s)}, budget {fmt_s(self.cfg.budget_minutes * 60)}, "
                 f"{len(self.replans())} re-plans)")  # fmt: skip
        return self.out / "report.html"

    def execute(self, stage: Stage) -> None:
        """Run one stage (a test's subclass fakes the work)."""
        stage.run()
