"""`ecd eval`: closed-loop evaluation of planners over a store split, with Ego-Shifting settings.

An evaluation is a set of *runs*, one per (planner, setting), where a setting is the agents
(log replay or reactive IDM) and one Ego-Shift (mode, max xy, max yaw, seed). Each run rolls out
every chosen scenario in batches and yields one row per episode. Output directory:

    OUT/config.json          resolved configuration, store manifest hash, the split's dataset record
                             (store_dataset: roadgraph capacity, formats; null for older stores), code version
    OUT/episodes.parquet     every episode of every run (one row each, with its intention class)
    OUT/summary.{md,csv,json} the protocol's metrics [%] with 95 % confidence intervals, per run
                             (full-episode: AR[95:75], AR90, OR, CR, PR; end-at-arrival: AR, OR,
                             CR, PR); summary.md and summary.json also per intention class of the
                             SDC's logged path, with the mean over episodes and over classes
    OUT/summary_intention.csv the per-intention table
    OUT/sweep.{png,svg}      with --sweep: each metric against shift magnitude, per planner
    OUT/runs/KEY/            one finished run: episodes.parquet + summary.json (written last)
    OUT/timing.json          written last: runs, episodes, seconds

With --num-shards N, shard I evaluates one contiguous block of whole batches of the scenarios and
writes all of the above for them into OUT/shard-IIIII-of-NNNNN/ (pipeline/shards.py, config.json
records the shard); `ecd merge eval` joins the N parts into what one process writes (pipeline/merge.py).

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
from pipeline.shards import WHOLE, Shard
from pipeline.store.loader import ScenarioStore, store_hash
from pipeline.tokenise import read_subset
from pipeline.util.atomic import atomic_path, write_json_atomic
from pipeline.util.defaults import DEFAULT_SWEEP_XY, DEFAULT_SWEEP_YAW
from pipeline.util.errors import InputError
from pipeline.util.outdir import claim_output_dir
from pipeline.util.progress import Progress
from pipeline.util.provenance import code_version, fingerprint
from pipeline.util.stats import Estimate, class_mean_interval, mean_interval, wilson
from pipeline.viz.sweep import plot_sweep
from sim.choices import Agents, Dynamics, IdmMode, Protocol, ShiftMode
from sim.config import SimConfig
from sim.env import Simulator
from sim.idm import IdmParams
from sim.intention import INTENTIONS, sdc_intention
from sim.planners import REFERENCE_PLANNERS, Planner, make_planner
from sim.protocol import Metric, metrics
from sim.rollout import episode_flags, rollout
from sim.shift import ShiftConfig

ALL_EPISODES, CLASS_MEAN = "all", "class mean"  # the two averages of the per-intention table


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
    protocol: Protocol = Protocol.FULL_EPISODE,
) -> pa.Table:
    """Roll out every scenario of `ids` once; one row per episode. planner_spec: how the planner
    was named (a reference name or a checkpoint path), kept so episodes can be re-simulated."""
    protocol = Protocol.parse(protocol)
    cfg = SimConfig(
        dynamics=planner.dynamics, agents=setting.agents, shift=setting.shift, idm=idm or IdmParams(),
        end_on_arrival=protocol.end_on_arrival,
    )  # fmt: skip
    cols: dict[str, list] = {}
    for batch in reader.batches(split, batch_size, device=device, ids=ids):
        sim = Simulator(batch, cfg)
        result = rollout(sim, planner)
        flags = {k: v.cpu().numpy() for k, v in episode_flags(result.final).items()}
        shift = result.final.shift.cpu().numpy()
        part = {
            "scenario_id": list(batch.scenario_id),
            "protocol": [str(protocol)] * batch.batch_size,
            "intention": [INTENTIONS[int(c)] for c in sdc_intention(batch).cpu()],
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


def validate(
    model,
    layout,
    store: Path,
    split: str,
    limit: int | None,
    agents: Agents,
    idm: IdmMode,
    protocol: Protocol,
    device,
    name: str,
) -> dict:
    """A trainer's closed-loop validation: the model's acting head on the first `limit` scenarios
    of `split` (all when None), unshifted; the protocol's metrics rounded to 4 digits, episodes."""
    reader = ScenarioStore(store)
    ids = reader.ids(split)
    ids = ids[:limit] if limit else ids
    table = run_episodes(reader, split, ids, LearnedPlanner(model, layout, name), Setting(agents, ShiftConfig()), 64,
                         str(device), idm=IdmMode(idm).params(), protocol=protocol)  # fmt: skip
    return {m: round(e.value, 4) for m, e in summarize(table, protocol).items()} | {"episodes": table.num_rows}


def table_protocol(episodes: pa.Table, where: object = "episodes") -> Protocol:
    """The one protocol of an episodes table (tables written before protocols existed: end-at-arrival)."""
    if "protocol" not in episodes.column_names:
        return Protocol.END_AT_ARRIVAL
    found = set(episodes.column("protocol").to_pylist())
    if len(found) != 1:
        raise InputError(f"{where}: episodes of several protocols ({', '.join(sorted(found))}) in one table")
    return Protocol.parse(found.pop())


def estimate(metric: Metric, values: np.ndarray) -> Estimate:
    """A metric's value and 95 % interval in percent: Wilson for a rate or a score, normal for a mean."""
    v = np.asarray(values, dtype=np.float64)
    if metric.kind in ("rate", "score"):
        return wilson(float(np.sum(v)), v.size).scaled(100)
    return mean_interval(v).scaled(100)


def summarize(episodes: pa.Table, protocol: Protocol | None = None) -> dict[str, Estimate]:
    """The protocol's metrics in percent with 95 % intervals (sim/protocol.py)."""
    protocol = table_protocol(episodes) if protocol is None else protocol
    return {m.name: estimate(m, episodes.column(m.column).to_numpy()) for m in metrics(protocol)}


def summarize_by_intention(episodes: pa.Table, protocol: Protocol) -> list[tuple[str, dict[str, Estimate]]]:
    """(class, estimates) for all episodes, the mean over the classes present, then each class."""
    classes = np.array(episodes.column("intention").to_pylist())
    out = [(ALL_EPISODES, summarize(episodes, protocol))]
    out.append((CLASS_MEAN, {
        m.name: class_mean_interval(episodes.column(m.column).to_numpy(), classes).scaled(100)
        for m in metrics(protocol)
    }))  # fmt: skip
    for label in INTENTIONS:
        keep = classes == label
        if keep.any():
            out.append((label, summarize(episodes.filter(pa.array(keep)), protocol)))
    return out


def estimate_fields(est: dict[str, Estimate], digits: int | None = 4) -> dict[str, float]:
    """M, M_low, M_high for every metric M of `est` (rounded to `digits`, None: as they are)."""
    out = {}
    for m, e in est.items():
        out[m], out[f"{m}_low"], out[f"{m}_high"] = e.value, e.low, e.high
    return out if digits is None else {k: round(v, digits) for k, v in out.items()}


RUN_IDENTITY = ("planner", "dynamics", "agents", "shift", "max_xy", "max_yaw_deg", "seed", "protocol")


def run_identity(planner: PlannerSpec, setting: Setting, protocol: Protocol) -> dict:
    """The fields of a summary row that name its run (RUN_IDENTITY, in that order)."""
    s = setting.shift
    return {
        "planner": planner.display, "dynamics": str(planner.dynamics), "agents": str(setting.agents),
        "shift": s.mode if s.active else "none", "max_xy": s.max_xy, "max_yaw_deg": round(math.degrees(s.max_yaw), 9),
        "seed": s.seed, "protocol": str(protocol),
    }  # fmt: skip


def summary_row(identity: dict, est: dict[str, Estimate]) -> dict:
    """A run's summary row: its identity, the episode count, the estimates."""
    return {k: identity[k] for k in RUN_IDENTITY} | {"episodes": next(iter(est.values())).n} | estimate_fields(est)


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
    protocol: Protocol = Protocol.FULL_EPISODE
    subset: Path | None = None  # a subset manifest: only its scenarios (then the first `limit` of them)

    def to_dict(self) -> dict:
        subset = {"subset": str(self.subset)} if self.subset else {}  # absent when unset: older runs still resume
        return subset | {
            "store": str(self.store), "split": self.split,
            "planners": [{"name": p.name, "dynamics": str(p.dynamics), "label": p.display} for p in self.planners],
            "settings": [
                {"agents": str(s.agents), "mode": str(s.shift.mode), "max_xy": s.shift.max_xy,
                 "max_yaw_deg": math.degrees(s.shift.max_yaw), "seed": s.shift.seed,
                 "sigma_fraction": s.shift.sigma_fraction, "max_retries": s.shift.max_retries}
                for s in self.settings
            ],
            "limit": self.limit, "sweep": self.sweep, "idm": asdict(self.idm), "protocol": str(self.protocol),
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
    protocol: Protocol = Protocol.FULL_EPISODE  # full-episode (published numbers) or end-at-arrival (sim/protocol.py)
    subset: Path | None = None  # a subset manifest (`ecd sample`): only its scenarios, e.g. PPO's training K
    shard: Shard = WHOLE  # this process's part of the scenarios (pipeline/shards.py); default: all

    @property
    def out_dir(self) -> Path:
        """Where this process writes: out, or out/shard-IIIII-of-NNNNN/ for one shard of several."""
        return self.shard.out_dir(self.out)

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
        protocol = Protocol.parse(self.protocol)
        return EvalPlan(self.store, self.split, tuple(specs), settings, self.limit, self.batch, self.sweep, idm,
                        protocol, self.subset)  # fmt: skip


def run(cfg: EvalConfig, progress: Progress | None = None) -> list[dict]:
    """Evaluate into cfg.out (resuming finished runs); returns the summary rows.

    A run that fails (a damaged store shard, Ctrl-C) before any (planner, setting) finished leaves
    no folder behind when it created cfg.out; later failures keep the finished runs for a resume."""
    out = cfg.out_dir
    existed = out.exists()
    try:
        return evaluate(cfg.plan(), out, cfg.device, progress, cfg.shard)
    except BaseException:
        if not existed and out.is_dir() and not any(out.glob("runs/*/summary.json")):
            shutil.rmtree(out, ignore_errors=True)
        raise


def report(rows: list[dict], out: Path) -> str:
    timing = json.loads((Path(out) / "timing.json").read_text())
    rate = timing["episodes"] / timing["seconds"] if timing["seconds"] else float("nan")
    sweep = ", sweep.png/svg" if (Path(out) / "sweep.png").is_file() else ""
    protocol = Protocol.parse(rows[0]["protocol"]) if rows else Protocol.FULL_EPISODE
    return (
        markdown_table(rows, protocol)
        + f"{timing['episodes']} episodes simulated in {timing['seconds']:.1f} s ({rate:.1f} episodes/s)\n"
        + f"wrote {out}/episodes.parquet, summary.md/csv/json, summary_intention.csv{sweep}"
    )


def evaluate(
    plan: EvalPlan, out: Path, device: str, progress: Progress | None = None, shard: Shard = WHOLE
) -> list[dict]:
    """Run every (planner, setting) of the plan into `out` (only `shard`'s scenarios); returns the summary rows."""
    reader = ScenarioStore(plan.store)
    if plan.split not in reader.splits:
        have = ", ".join(reader.splits) or "none"
        raise InputError(f"{plan.store}: no split {plan.split!r} (the store has {have})")
    ids = reader.ids(plan.split)
    if plan.subset is not None:
        wanted = read_subset(plan.subset)
        missing = sorted(set(wanted) - set(ids))
        if missing:
            raise InputError(f"{plan.subset}: {len(missing)} scenario ids are not in split {plan.split!r} of "
                             f"{plan.store} (first: {missing[0]})")  # fmt: skip
        keep = set(wanted)
        ids = [i for i in ids if i in keep]  # store order
    ids = ids[: plan.limit] if plan.limit is not None else ids
    if not ids:
        raise InputError(f"{plan.store}: split {plan.split!r} has no scenarios to evaluate")
    manifest = store_hash(plan.store)
    # The batch size and device do not change results: they stay out of the fingerprint.
    key = fingerprint({"plan": plan.to_dict(), "ids": ids, "manifest": manifest})
    runs = [(p, s) for p in plan.planners for s in plan.settings]
    sharded = {}
    if not shard.whole:  # whole batches of the single run, so that the merged episodes are its own
        span = shard.span(len(ids), plan.batch, f"batches of --batch {plan.batch} over {len(ids)} scenarios")
        record = shard.record(span, len(ids), key, runs=[_run_key(p, s) for p, s in runs])
        ids, sharded = ids[span.start : span.stop], {"shard": record}
        key = fingerprint({"run": key, "shard": record})
    out = Path(out)
    claim_output_dir(out, "config.json", key, "an evaluation")
    out.mkdir(parents=True, exist_ok=True)
    # store_dataset (what the split was made from, its roadgraph capacity: `ecd report` compares it) is a function
    # of the manifest, already fingerprinted: recorded, never fingerprinted, so earlier eval folders still resume.
    write_json_atomic(out / "config.json", {
        "fingerprint": key, **plan.to_dict(), "scenarios": len(ids), "store_manifest_sha256": manifest,
        "store_dataset": store_dataset(reader, plan.split), "code_version": code_version(), "batch": plan.batch,
        "device": device, **sharded,
    })  # fmt: skip
    rows, tables, timings = [], [], []
    for spec, setting in runs:
        run_dir = out / "runs" / _run_key(spec, setting)
        done = run_dir / "summary.json"
        timing = None  # set when this run is simulated now (not resumed)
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
                reader, plan.split, ids, planner, setting, plan.batch, device, tick, spec.name, plan.idm, plan.protocol
            )
            seconds = time.perf_counter() - start
            run_dir.mkdir(parents=True, exist_ok=True)
            with atomic_path(run_dir / "episodes.parquet") as tmp:
                pq.write_table(table, tmp)
            timing = {"seconds": round(seconds, 3), "episodes_per_s": round(table.num_rows / seconds, 2)}
        row = summary_row(run_identity(spec, setting, plan.protocol), summarize(table, plan.protocol))
        if timing is not None:
            write_json_atomic(done, {**row, **timing})  # last: marks the run done
        timings.append(json.loads(done.read_text()).get("seconds", math.nan))
        rows.append(row)
        tables.append(table)
    write_evaluation(out, rows, tables, plan.protocol, plan.sweep, timings)
    return rows


def store_dataset(reader: ScenarioStore, split: str) -> dict | None:
    """The split's dataset record in the store manifest (formats, roadgraph points, capacity, WOMD version;
    pipeline.store.ingest.dataset_info); None for stores made before it was recorded."""
    return reader.manifest["splits"][split].get("dataset")


def _run_key(spec: PlannerSpec, setting: Setting) -> str:
    """The folder OUT/runs/KEY/ of one (planner, setting)."""
    return f"{spec.slug}__{setting.slug}"


def write_evaluation(
    out: Path, rows: list[dict], tables: list[pa.Table], protocol: Protocol, sweep: bool, timings: list[float]
) -> None:
    """OUT's tables of finished runs (rows[i]: the summary row of episodes tables[i], timings[i] its seconds):
    episodes.parquet, summary.*, sweep.* (sweep) and timing.json, written last."""
    by_class = [(row, summarize_by_intention(table, protocol)) for row, table in zip(rows, tables, strict=True)]
    all_episodes = pa.concat_tables(tables)
    with atomic_path(out / "episodes.parquet") as tmp:
        pq.write_table(all_episodes, tmp)
    write_summaries(out, rows, protocol, by_class)
    if sweep:
        plot_sweep(rows, out / "sweep")
    write_json_atomic(out / "timing.json", {"runs": len(rows), "episodes": all_episodes.num_rows,
                                            "seconds": round(float(np.nansum(timings)), 3)})  # fmt: skip


# --------------------------------------------------------------------------- tables


def _fmt(row: dict, m: str) -> str:
    return f"{row[m]:.2f} [{row[m + '_low']:.2f}, {row[m + '_high']:.2f}]"


def interval_note(protocol: Protocol) -> str:
    """Which interval each of the protocol's metrics gets, as one sentence under a table."""
    kinds = metrics(protocol)
    wilson_ = ", ".join(m.name for m in kinds if m.kind != "mean")
    means = ", ".join(m.name for m in kinds if m.kind == "mean")
    return (f"Protocol {protocol} (sim/protocol.py). 95 % confidence intervals in brackets: Wilson for {wilson_}; "
            f"normal approximation for the mean {means}.")  # fmt: skip


def markdown_table(rows: list[dict], protocol: Protocol = Protocol.FULL_EPISODE) -> str:
    names = [m.name for m in metrics(protocol)]
    head = ("planner", "dynamics", "agents", "shift", "max xy [m]", "max yaw [deg]", "episodes") + tuple(
        f"{m} [%]" for m in names
    )
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append(
            f"| {r['planner']} | {r['dynamics']} | {r['agents']} | {r['shift']} | {r['max_xy']:g} | "
            f"{r['max_yaw_deg']:g} | {r['episodes']} | " + " | ".join(_fmt(r, m) for m in names) + " |"
        )
    lines.append("")
    lines.append(interval_note(protocol))
    return "\n".join(lines) + "\n"


def intention_rows(by_class: list[tuple[dict, list[tuple[str, dict[str, Estimate]]]]]) -> list[dict]:
    """One row per (run, class): the run's identifying fields, the class and its estimates."""
    out = []
    for run, classes in by_class:
        keys = {k: run[k] for k in ("planner", "dynamics", "agents", "shift", "max_xy", "max_yaw_deg", "seed")}
        for label, est in classes:
            out.append({**keys, "intention": label, "episodes": next(iter(est.values())).n} | estimate_fields(est))
    return out


def intention_table(rows: list[dict], protocol: Protocol) -> str:
    names = [m.name for m in metrics(protocol)]
    head = ("planner", "dynamics", "agents", "shift", "intention", "episodes") + tuple(f"{m} [%]" for m in names)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["planner"], r["dynamics"], r["agents"], r["shift"], r["intention"], str(r["episodes"])]
        lines.append("| " + " | ".join(cells + [_fmt(r, m) for m in names]) + " |")
    lines.append("")
    lines.append(
        f"By the intention class of the SDC's logged path (sim/intention.py): `{ALL_EPISODES}` is the mean over "
        f"episodes, `{CLASS_MEAN}` the mean over the classes present (the published 'average over classes')."
    )
    return "\n".join(lines) + "\n"


def write_summaries(out: Path, rows: list[dict], protocol: Protocol = Protocol.FULL_EPISODE, by_class=()) -> None:
    irows = intention_rows(list(by_class))
    write_json_atomic(out / "summary.json", {"protocol": str(protocol), "runs": rows, "by_intention": irows})
    text = markdown_table(rows, protocol)
    if irows:
        text += "\n" + intention_table(irows, protocol)
    with atomic_path(out / "summary.md") as tmp:
        tmp.write_text(text)
    with atomic_path(out / "summary.csv") as tmp:
        pacsv.write_csv(pa.Table.from_pylist(rows), tmp)
    if irows:
        with atomic_path(out / "summary_intention.csv") as tmp:
            pacsv.write_csv(pa.Table.from_pylist(irows), tmp)
