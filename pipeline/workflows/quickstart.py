"""`ecd quickstart`: the whole EasyChauffeur pipeline at smoke scale on generated data, as one
resumable command that ends in one report.

Stages, each with its outputs in OUT/<stage> (a re-run skips the finished ones, an interrupted
one resumes through the stage's own resume):

    data          ecd synth: WOMD-format TFRecords (the embedded default data's generator)
    store         ecd ingest: both splits into OUT/store
    il-bicycle    ecd train il --dynamics bicycle, `tiny`
    il-waypoints  ecd train il --dynamics delta (the paper's waypoints), `tiny`
    embed         ecd embed: il-bicycle's latents of the training split
    sample        ecd sample --method sne --k K
    ppo           ecd train ppo from il-bicycle on the K scenarios
    eval          ecd eval: expert, IDM, both IL planners and PPO with log replay and reactive
                  agents; the learned planners again under the LIGHT and HEAVY Ego-Shift
    render        one success and one failure of the PPO planner (reactive agents)
    report        OUT/report.md and the self-contained OUT/report.html

Sizes follow the time budget (`scale_for_budget`): scenarios, K and env-steps in proportion to
it. OUT/quickstart.json records the resolved configuration and the paths the stages are given;
a finished stage writes OUT/stages/<stage>.json (its seconds) last, so it is skipped on the next run.

The stages are given absolute paths (the store, the checkpoints, the subset, the folders), so
what they record (an eval's store and planners, PPO's init and subset) names the same folders
from any working directory: `ecd render episodes OUT/eval/...` and `ecd report` work from
anywhere, and find the folders again after OUT was moved (pipeline/render.py `locate`). Folders
made before quickstart.json recorded "paths" keep the paths relative to their cwd that their
stages' fingerprints hold, so they still resume.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from pipeline.util.atomic import write_json_atomic
from pipeline.util.errors import InputError
from pipeline.util.provenance import code_version, fingerprint
from pipeline.workflows import costs
from sim.choices import Agents, Dynamics, ShiftMode

REFERENCE_MINUTES = 20.0  # the budget the sizes below are calibrated for (2-core CPU, docs/quickstart.md)
SHIFTS = {"light": (1.0, 4.0), "heavy": (5.0, 20.0)}  # the paper's Ego-Shift settings: max xy [m], max yaw [deg]


@dataclass(frozen=True)
class QuickScale:
    """How big each stage is."""

    train: int = 320  # training scenarios generated
    val: int = 80  # validation scenarios generated (every evaluation uses all of them)
    il_epochs: int = 10  # per IL run (320 scenarios: 200 optimiser steps of 128 samples per epoch)
    k: int = 64  # SNE-sampled training scenarios for PPO
    ppo_steps: int = 102_400  # env-steps (80 iterations of 64 envs x 20 steps)
    ppo_envs: int = 64
    seed: int = 0


def scale_for_budget(minutes: float) -> QuickScale:
    """The sizes for a time budget: every size (scenarios, K, env-steps) in proportion to it, with
    floors that keep each stage meaningful (a scenario run per network family, a t-SNE pool).
    Below the reference budget IL's epochs shrink too (to at least 2), because the floor on the
    scenarios would otherwise leave IL most of a small budget."""
    if minutes <= 0:
        raise InputError(f"--budget-minutes must be > 0, got {minutes:g}")
    base = QuickScale()
    f = minutes / REFERENCE_MINUTES
    per_iteration = base.ppo_envs * 20
    return replace(
        base,
        train=max(40, round(base.train * f)),
        il_epochs=min(base.il_epochs, max(2, round(base.il_epochs * f))),
        val=max(10, round(base.val * f)),
        k=max(8, round(base.k * f)),
        ppo_steps=max(2, round(base.ppo_steps * f / per_iteration)) * per_iteration,
    )


@dataclass(frozen=True)
class QuickstartConfig:
    out: Path = Path("runs/quickstart")
    budget_minutes: float = REFERENCE_MINUTES
    device: str = "cpu"
    workers: int = 2  # ecd synth and ingest processes

    @property
    def scale(self) -> QuickScale:
        return scale_for_budget(self.budget_minutes)


@dataclass(frozen=True)
class Stage:
    name: str
    estimate_s: float  # the cost model's estimate on the reference machine
    run: Callable[[], None]


def _estimates(s: QuickScale) -> dict[str, float]:
    """Seconds per stage on the reference 2-core CPU (pipeline/workflows/costs.py, the model `ecd
    reproduce` uses too): the quickstart's sizes at its rates, measured by a whole `make run`."""
    il = costs.il_seconds("tiny", "cpu", s.train, s.il_epochs)  # either action space
    evaluations = s.val * (5 * 2 + 3 * 2)  # 5 planners x 2 agent settings + 3 learned x 2 shifts
    return {
        "data": costs.synth_seconds(s.train + s.val), "store": costs.ingest_seconds(s.train + s.val),
        "il-bicycle": il, "il-waypoints": il, "embed": costs.embed_seconds("tiny", "cpu", s.train),
        "sample": costs.sample_seconds("sne", s.train),
        "ppo": costs.ppo_seconds("tiny", "cpu", s.ppo_steps, s.ppo_envs),
        "eval": costs.eval_seconds("tiny", "cpu", evaluations), "render": 5.0, "report": 1.0,
    }  # fmt: skip


def _relative_paths(out: Path) -> bool:
    """OUT was made before quickstart.json recorded "paths": its stages were given paths relative
    to the cwd (their fingerprints hold them), so they are given the same ones again."""
    try:
        return "paths" not in json.loads((out / "quickstart.json").read_text())
    except (OSError, ValueError, TypeError):
        return False


def _fmt_s(seconds: float) -> str:
    m, s = divmod(round(seconds), 60)
    return f"{m}m{s:02d}s" if m else f"{s}s"


class Quickstart:
    """The stages of one quickstart directory and their execution."""

    def __init__(self, cfg: QuickstartConfig, say: Callable[[str], None] = print) -> None:
        self.cfg, self.scale, self.say = cfg, cfg.scale, say
        self.out = Path(cfg.out)
        if not _relative_paths(self.out):
            self.out = self.out.resolve()
        self.store = self.out / "store"
        self.data = self.out / "data"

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
        est = _estimates(self.scale)
        steps = [
            ("data", self._data), ("store", self._store), ("il-bicycle", lambda: self._il(Dynamics.BICYCLE)),
            ("il-waypoints", lambda: self._il(Dynamics.DELTA)), ("embed", self._embed), ("sample", self._sample),
            ("ppo", self._ppo), ("eval", self._eval), ("render", self._render), ("report", self._report),
        ]  # fmt: skip
        return [Stage(name, est[name], fn) for name, fn in steps]

    def _data(self) -> None:
        from pipeline.synth.run import SynthConfig, synth, synth_is_current

        cfg = SynthConfig(out=self.data, train=self.scale.train, val=self.scale.val, seed=self.scale.seed)
        if not synth_is_current(cfg):
            synth(cfg, workers=self.cfg.workers)

    def _store(self) -> None:
        from pipeline.store.ingest import IngestConfig
        from pipeline.store.ingest import run as ingest

        for split in ("train", "val"):
            ingest(IngestConfig(sources=(str(self.data / f"{split}.tfrecord"),), out=self.store, split=split),
                   workers=self.cfg.workers)  # fmt: skip

    def _il(self, dynamics: Dynamics) -> None:
        from pipeline import train_il
        from pipeline.training.il_config import ILConfig, RunControl

        name = "il-bicycle" if dynamics is Dynamics.BICYCLE else "il-waypoints"
        out = self.run_dir(name)
        epochs = self.scale.il_epochs
        cfg = ILConfig(dynamics, "tiny", lr=5e-4, lr_schedule="cosine", epochs=epochs, batch_size=128,
                                seed=self.scale.seed, val_every=max(1, epochs // 5))  # fmt: skip
        control = RunControl(self.store, out, resume=(out / "checkpoint" / "trainer.pt").is_file(),
                                      device=self.cfg.device)  # fmt: skip
        train_il.run(cfg, control)

    def _embed(self) -> None:
        from pipeline import embed

        embed.run(embed.EmbedConfig(self.store, self.run_dir("il-bicycle") / "checkpoint", self.run_dir("embed"),
                                    "train", device=self.cfg.device))  # fmt: skip

    def _sample(self) -> None:
        from pipeline import sample
        from pipeline.util.choices import Method

        cfg = sample.SampleConfig(self.store, self.subset, Method.SNE, self.scale.k, "train", self.scale.seed,
                                  self.run_dir("embed"))  # fmt: skip
        sample.run(cfg)

    def _ppo(self) -> None:
        from pipeline import train_ppo
        from pipeline.training.ppo_config import PPOControl, preset_config

        out = self.run_dir("ppo")
        iterations = self.scale.ppo_steps // (self.scale.ppo_envs * 20)
        cfg = preset_config("tiny", num_envs=self.scale.ppo_envs, total_steps=self.scale.ppo_steps,
                                      seed=self.scale.seed, val_every=max(1, iterations // 8),
                                      checkpoint_every=max(1, iterations // 8))  # fmt: skip
        control = PPOControl(self.store, out, self.run_dir("il-bicycle") / "checkpoint", self.subset,
                                       resume=(out / "config.json").is_file(), device=self.cfg.device)  # fmt: skip
        train_ppo.run(cfg, control)

    def planners(self) -> dict[str, str]:
        """Name in the report -> what `ecd eval --planner` takes."""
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

    def _eval(self) -> None:
        from pipeline import evaluate

        planners = self.planners()
        for folder, (agents, shift, xy, yaw, names) in self.settings().items():
            cfg = evaluate.EvalConfig(self.store, self.eval_dir(folder), "val", tuple(planners[n] for n in names),
                                      agents=agents, shift=shift, max_xy=xy or 1.0, max_yaw_deg=yaw or 4.0,
                                      device=self.cfg.device)  # fmt: skip
            evaluate.run(cfg)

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
        """Record the resolved configuration; refuse a folder made with another one."""
        record = {"budget_minutes": self.cfg.budget_minutes, "scale": asdict(self.scale)}
        key = fingerprint(record)
        path = self.out / "quickstart.json"
        if path.is_file():
            old = json.loads(path.read_text())
            if old.get("fingerprint") != key:
                raise InputError(f"{self.out}: holds a quickstart with another budget or scale "
                                 f"({old.get('budget_minutes')} minutes); choose another --out")  # fmt: skip
            return
        if self.out.exists() and any(self.out.iterdir()):
            raise InputError(f"{self.out}: exists and does not hold an ecd quickstart; choose another --out")
        self.out.mkdir(parents=True, exist_ok=True)
        extra = {"fingerprint": key, "device": self.cfg.device, "code_version": code_version(), "paths": self.paths()}
        write_json_atomic(path, record | extra)

    def done(self, stage: str) -> dict | None:
        path = self.out / "stages" / f"{stage}.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def run(self) -> Path:
        self.claim()
        stages = self.stages()
        t0 = time.perf_counter()
        ratio = 1.0  # measured / estimated seconds of the stages run so far
        measured = estimated = 0.0
        for i, stage in enumerate(stages, 1):
            head = f"[{i}/{len(stages)}] {stage.name}"
            if (prior := self.done(stage.name)) is not None:
                self.say(f"{head}: done earlier ({_fmt_s(prior['seconds'])}), skipped")
                continue
            left = ratio * sum(s.estimate_s for s in stages[i - 1 :])
            self.say(f"{head}: running (elapsed {_fmt_s(time.perf_counter() - t0)}, about {_fmt_s(left)} left)")
            start = time.perf_counter()
            stage.run()
            seconds = time.perf_counter() - start
            write_json_atomic(self.out / "stages" / f"{stage.name}.json", {"seconds": round(seconds, 2)})
            measured, estimated = measured + seconds, estimated + stage.estimate_s
            ratio = measured / estimated if estimated else 1.0
            self.say(f"{head}: done in {_fmt_s(seconds)}")
        self.say(f"quickstart finished in {_fmt_s(time.perf_counter() - t0)}")
        return self.out / "report.html"
