"""`ecd eval`: closed-loop evaluation of planners over a store split, with Ego-Shifting settings.

An evaluation is a set of *runs*, one per (planner, setting), where a setting is the agents
(log replay or reactive IDM) and one Ego-Shift (mode, max xy, max yaw, seed). Each run rolls out
every chosen scenario in batches and yields one row per episode. Output directory:

    OUT/config.json          resolved configuration, store manifest hash, code version
    OUT/episodes.parquet     every episode of every run (one row each)
    OUT/summary.{md,csv,json} AR, OR, CR, PR [%] with 95 % confidence intervals, per run
    OUT/sweep.{png,svg}      with --sweep: each metric against shift magnitude, per planner
    OUT/runs/KEY/            one finished run: episodes.parquet + summary.json (written last)

Runs are written atomically as they finish; a re-run with the same arguments skips the runs
already done (an interrupted sweep resumes from the finished settings), and one with different
arguments into the same directory is refused.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from model.checkpoint import is_checkpoint
from model.planner import LearnedPlanner
from pipeline.store.loader import ScenarioStore, store_hash
from pipeline.util.atomic import atomic_path, write_json_atomic
from pipeline.util.defaults import DEFAULT_SWEEP_XY, DEFAULT_SWEEP_YAW
from pipeline.util.errors import InputError
from pipeline.util.outdir import claim_output_dir
from pipeline.util.progress import Progress
from pipeline.util.provenance import code_version, fingerprint
from pipeline.util.stats import Estimate, mean_interval, wilson
from pipeline.viz.sweep import plot_sweep
from sim.choices import Agents, Dynamics, IdmMode, ShiftMode
from sim.config import SimConfig
from sim.env import Simulator
from sim.idm import IdmParams
from sim.planners import REFERENCE_PLANNERS, Planner, make_planner
from sim.rollout import EPISODE_METRICS, episode_flags, rollout
from sim.shift import ShiftConfig

METRICS = tuple(EPISODE_METRICS)  # AR, OR, CR, PR
RATE_FLAGS = {m: f for m, f in EPISODE_METRICS.items() if m != "PR"}  # rates with Wilson intervals


@dataclass(frozen=True)
class Setting:
    agents: Agents
    shift: ShiftConfig

    @property
    def label(self) -> str:
        return f"{self.agents} agents, shift {self.shift.label}"

    @property
    def slug(self) -> str:
        s = self.shift
        if not s.active:
            return f"{self.agents}__none"
        return f"{self.agents}__{s.mode}-xy{s.max_xy:g}-yaw{math.degrees(s.max_yaw):g}-seed{s.seed}"


@dataclass(frozen=True)
class PlannerSpec:
    name: str  # a reference planner's name or a checkpoint directory
    dynamics: Dynamics
    label: str | None = None  # how tables name it (the planner's own name); default: name

    @property
    def display(self) -> str:
        return self.label or self.name

    @property
    def slug(self) -> str:
        label = self.name if self.name in REFERENCE_PLANNERS else "ckpt-" + re.sub(r"[^A-Za-z0-9._-]+", "_", self.name)
        return f"{label}-{self.dynamics}"


def make_setting(agents: Agents | str, mode: ShiftMode | str, xy: float, yaw_deg: float, seed: int) -> Setting:
    """A setting whose unused magnitudes are 0 (so `none` and `axis` runs never show a yaw)."""
    agents, mode = Agents.parse(agents), ShiftMode.parse(mode)
    xy = xy if mode in ("axis", "both") else 0.0
    yaw_deg = yaw_deg if mode in ("yaw", "both") else 0.0
    if mode != "none" and xy == 0 and yaw_deg == 0:
        mode = "none"
    return Setting(agents, ShiftConfig(mode=mode, max_xy=xy, max_yaw=math.radians(yaw_deg), seed=seed))


def _setting_for(agents: str, xy: float, yaw_deg: float, seed: int) -> Setting:
    mode = "none" if xy == 0 and yaw_deg == 0 else "axis" if yaw_deg == 0 else "yaw" if xy == 0 else "both"
    return make_setting(agents, mode, xy, yaw_deg, seed)


def sweep_settings(agents: str, xy: Sequence[float], yaw_deg: Sequence[float], seed: int) -> list[Setting]:
    """The grid max yaw x max xy (paper: {0, 4, 8, 15, 20} deg x {0..5} m)."""
    return [_setting_for(agents, x, y, seed) for y in yaw_deg for x in xy]


# --------------------------------------------------------------------------- one run


def resolve_planner(name: str, dynamics: Dynamics | str | None = None) -> Planner:
    """A reference planner by name, or a trained checkpoint directory."""
    if name in REFERENCE_PLANNERS:
        return make_planner(name, dynamics)
    if is_checkpoint(name):
        return LearnedPlanner.load(Path(name), dynamics)
    if Path(name).exists():
        raise InputError(f"{name}: not a checkpoint (needs config.json and model.pt)")
    return make_planner(name, dynamics)  # the unknown-planner error


def run_episodes(
    reader: ScenarioStore,
    split: str,
    ids: list[str],
    planner: Planner,
    setting: Setting,
    batch_size: int,
    device: str,
    progress: Callable[[int], None] | None = None,
    planner_spec: str | None = None,
    idm: IdmParams | None = None,
) -> pa.Table:
    """Roll out every scenario of `ids` once; one row per episode. planner_spec: how the planner
    was named (a reference name or a checkpoint path), kept so episodes can be re-simulated."""
    cfg = SimConfig(dynamics=planner.dynamics, agents=setting.agents, shift=setting.shift, idm=idm or IdmParams())
    cols: dict[str, list] = {}
    for batch in reader.batches(split, batch_size, device=device, ids=ids):
        sim = Simulator(batch, cfg)
        result = rollout(sim, planner)
        flags = {k: v.cpu().numpy() for k, v in episode_flags(result.final).items()}
        shift = result.final.shift.cpu().numpy()
        part = {
            "scenario_id": list(batch.scenario_id),
            "planner": [planner.name] * batch.batch_size,
            "planner_spec": [planner_spec or planner.name] * batch.batch_size,
            "dynamics": [str(planner.dynamics)] * batch.batch_size,
            "agents": [str(setting.agents)] * batch.batch_size,
            "shift_mode": [setting.shift.mode if setting.shift.active else "none"] * batch.batch_size,
            "max_xy": [setting.shift.max_xy] * batch.batch_size,
            "max_yaw_deg": [round(math.degrees(setting.shift.max_yaw), 9)] * batch.batch_size,
            "seed": [setting.shift.seed] * batch.batch_size,
            "setting": [setting.slug] * batch.batch_size,
            "shift_dx": shift[:, 0].tolist(),
            "shift_dy": shift[:, 1].tolist(),
            "shift_dyaw": shift[:, 2].tolist(),
            "shift_draw": result.final.shift_draw.cpu().tolist(),
            **{k: v.tolist() for k, v in flags.items()},
        }
        for k, v in part.items():
            cols.setdefault(k, []).extend(v)
        if progress:
            progress(batch.batch_size)
    return pa.table(cols)


def summarize(episodes: pa.Table) -> dict[str, Estimate]:
    """AR, OR, CR, PR in percent with 95 % intervals (Wilson for rates, normal for mean PR)."""
    n = episodes.num_rows
    out = {m: wilson(int(np.sum(episodes.column(f).to_numpy())), n).scaled(100) for m, f in RATE_FLAGS.items()}
    out["PR"] = mean_interval(episodes.column(EPISODE_METRICS["PR"]).to_numpy()).scaled(100)
    return {m: out[m] for m in METRICS}


def _summary_row(planner: PlannerSpec, setting: Setting, est: dict[str, Estimate]) -> dict:
    s = setting.shift
    row = {
        "planner": planner.display, "dynamics": str(planner.dynamics), "agents": str(setting.agents),
        "shift": s.mode if s.active else "none", "max_xy": s.max_xy, "max_yaw_deg": round(math.degrees(s.max_yaw), 9),
        "seed": s.seed, "episodes": est["AR"].n,
    }  # fmt: skip
    for m, e in est.items():
        row[m], row[f"{m}_low"], row[f"{m}_high"] = round(e.value, 4), round(e.low, 4), round(e.high, 4)
    return row


# --------------------------------------------------------------------------- an evaluation


@dataclass(frozen=True)
class EvalPlan:
    store: Path
    split: str
    planners: tuple[PlannerSpec, ...]
    settings: tuple[Setting, ...]
    limit: int | None
    batch: int
    sweep: bool
    idm: IdmParams = field(default_factory=IdmParams)  # reactive agents' conventions

    def to_dict(self) -> dict:
        return {
            "store": str(self.store), "split": self.split,
            "planners": [{"name": p.name, "dynamics": str(p.dynamics), "label": p.display} for p in self.planners],
            "settings": [
                {"agents": str(s.agents), "mode": str(s.shift.mode), "max_xy": s.shift.max_xy,
                 "max_yaw_deg": math.degrees(s.shift.max_yaw), "seed": s.shift.seed,
                 "sigma_fraction": s.shift.sigma_fraction, "max_retries": s.shift.max_retries}
                for s in self.settings
            ],
            "limit": self.limit, "sweep": self.sweep, "idm": asdict(self.idm),
        }  # fmt: skip


@dataclass(frozen=True)
class EvalConfig:
    """`ecd eval`: what to evaluate (planners x settings) on which data, and where to write it."""

    store: Path
    out: Path
    split: str = "val"
    planners: tuple[str, ...] = ("expert",)  # reference planner names or checkpoint directories
    dynamics: Dynamics | None = None  # default: each planner's own (expert: delta, others: bicycle)
    agents: Agents = Agents.LOG
    shift: ShiftMode = ShiftMode.NONE
    max_xy: float = 1.0  # m (the paper's LIGHT)
    max_yaw_deg: float = 4.0  # deg (LIGHT)
    seed: int = 0  # the same seed gives every planner the same shifts
    sweep: bool = False  # the grid sweep_yaw x sweep_xy instead of one shift
    sweep_xy: tuple[float, ...] = field(default=DEFAULT_SWEEP_XY)
    sweep_yaw: tuple[float, ...] = field(default=DEFAULT_SWEEP_YAW)
    limit: int | None = None  # only the split's first N scenarios
    batch: int = 64  # scenarios simulated together (does not change results)
    device: str = "cpu"
    idm: IdmMode = IdmMode.WAYMAX  # reactive agents: Waymax's IDM conventions or ecd's (sim/idm.py)

    def plan(self) -> EvalPlan:
        if not self.planners:
            raise InputError("--planner: name at least one planner")
        specs = []
        for name in self.planners:
            p = resolve_planner(name, self.dynamics)
            specs.append(PlannerSpec(name, p.dynamics, p.name))
        if self.sweep:
            for y in self.sweep_yaw:  # validate every magnitude before running anything
                ShiftConfig(mode="yaw", max_yaw=math.radians(y))
            for x in self.sweep_xy:
                ShiftConfig(mode="axis", max_xy=x)
            settings = tuple(sweep_settings(self.agents, self.sweep_xy, self.sweep_yaw, self.seed))
        else:
            settings = (make_setting(self.agents, self.shift, self.max_xy, self.max_yaw_deg, self.seed),)
        idm = IdmMode(self.idm).params()
        return EvalPlan(self.store, self.split, tuple(specs), settings, self.limit, self.batch, self.sweep, idm)


def run(cfg: EvalConfig, progress: Progress | None = None) -> list[dict]:
    """Evaluate into cfg.out (resuming finished runs); returns the summary rows.

    A run that fails (a damaged store shard, Ctrl-C) before any (planner, setting) finished leaves
    no folder behind when it created cfg.out; later failures keep the finished runs for a resume."""
    out = Path(cfg.out)
    existed = out.exists()
    try:
        return evaluate(cfg.plan(), out, cfg.device, progress)
    except BaseException:
        if not existed and out.is_dir() and not any(out.glob("runs/*/summary.json")):
            shutil.rmtree(out, ignore_errors=True)
        raise


def report(rows: list[dict], out: Path) -> str:
    timing = json.loads((Path(out) / "timing.json").read_text())
    rate = timing["episodes"] / timing["seconds"] if timing["seconds"] else float("nan")
    sweep = ", sweep.png/svg" if (Path(out) / "sweep.png").is_file() else ""
    return (
        markdown_table(rows)
        + f"{timing['episodes']} episodes simulated in {timing['seconds']:.1f} s ({rate:.1f} episodes/s)\n"
        + f"wrote {out}/episodes.parquet, summary.md/csv/json{sweep}"
    )


def evaluate(plan: EvalPlan, out: Path, device: str, progress: Progress | None = None) -> list[dict]:
    """Run every (planner, setting) of the plan into `out`; returns the summary rows."""
    reader = ScenarioStore(plan.store)
    if plan.split not in reader.splits:
        have = ", ".join(reader.splits) or "none"
        raise InputError(f"{plan.store}: no split {plan.split!r} (the store has {have})")
    ids = reader.ids(plan.split)[: plan.limit] if plan.limit is not None else reader.ids(plan.split)
    if not ids:
        raise InputError(f"{plan.store}: split {plan.split!r} has no scenarios to evaluate")
    manifest = store_hash(plan.store)
    # The batch size and device do not change results: they stay out of the fingerprint.
    key = fingerprint({"plan": plan.to_dict(), "ids": ids, "manifest": manifest})
    out = Path(out)
    claim_output_dir(out, "config.json", key, "an evaluation")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "config.json", {
        "fingerprint": key, **plan.to_dict(), "scenarios": len(ids), "store_manifest_sha256": manifest,
        "code_version": code_version(), "batch": plan.batch, "device": device,
    })  # fmt: skip
    rows, tables, timings = [], [], []
    runs = [(p, s) for p in plan.planners for s in plan.settings]
    for spec, setting in runs:
        run_dir = out / "runs" / f"{spec.slug}__{setting.slug}"
        done = run_dir / "summary.json"
        if done.is_file():
            table = pq.read_table(run_dir / "episodes.parquet")
        else:
            planner = resolve_planner(spec.name, spec.dynamics)
            counter = [0]

            def tick(n: int, _label=f"{spec.slug} {setting.slug}", _counter=counter) -> None:
                _counter[0] += n
                if progress:
                    progress(_label, _counter[0], len(ids))

            start = time.perf_counter()
            table = run_episodes(
                reader, plan.split, ids, planner, setting, plan.batch, device, tick, spec.name, plan.idm
            )
            seconds = time.perf_counter() - start
            run_dir.mkdir(parents=True, exist_ok=True)
            with atomic_path(run_dir / "episodes.parquet") as tmp:
                pq.write_table(table, tmp)
            timing = {"seconds": round(seconds, 3), "episodes_per_s": round(table.num_rows / seconds, 2)}
            write_json_atomic(done, {**_summary_row(spec, setting, summarize(table)), **timing})  # last: marks it done
        row = _summary_row(spec, setting, summarize(table))
        timings.append(json.loads(done.read_text()).get("seconds", math.nan))
        rows.append(row)
        tables.append(table)
    all_episodes = pa.concat_tables(tables)
    with atomic_path(out / "episodes.parquet") as tmp:
        pq.write_table(all_episodes, tmp)
    write_summaries(out, rows)
    if plan.sweep:
        plot_sweep(rows, out / "sweep")
    write_json_atomic(out / "timing.json", {"runs": len(rows), "episodes": all_episodes.num_rows,
                                            "seconds": round(float(np.nansum(timings)), 3)})  # fmt: skip
    return rows


# --------------------------------------------------------------------------- tables


def _fmt(row: dict, m: str) -> str:
    return f"{row[m]:.2f} [{row[m + '_low']:.2f}, {row[m + '_high']:.2f}]"


def markdown_table(rows: list[dict]) -> str:
    head = ("planner", "dynamics", "agents", "shift", "max xy [m]", "max yaw [deg]", "episodes") + tuple(
        f"{m} [%]" for m in METRICS
    )
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append(
            f"| {r['planner']} | {r['dynamics']} | {r['agents']} | {r['shift']} | {r['max_xy']:g} | "
            f"{r['max_yaw_deg']:g} | {r['episodes']} | " + " | ".join(_fmt(r, m) for m in METRICS) + " |"
        )
    lines.append("")
    lines.append("95 % confidence intervals in brackets: Wilson for AR, OR, CR; normal approximation for mean PR.")
    return "\n".join(lines) + "\n"


def write_summaries(out: Path, rows: list[dict]) -> None:
    write_json_atomic(out / "summary.json", {"runs": rows})
    with atomic_path(out / "summary.md") as tmp:
        tmp.write_text(markdown_table(rows))
    with atomic_path(out / "summary.csv") as tmp:
        pacsv.write_csv(pa.Table.from_pylist(rows), tmp)
