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
writes all of the above for them into OUT/shard-IIIII-of-NNNNN/ (pipeline/store/sharding.py, config.json
records the shard); `ecd merge eval` joins the N parts into what one process writes (pipeline/merge.py).

Runs are written atomically as they finish; a re-run with the same arguments skips the runs
already done (an interrupted sweep resumes from the finished settings), and one with different
arguments into the same directory is refused.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pyarrow.parquet as pq

from pipeline.episodes.episode_runner import run_episodes
from pipeline.episodes.settings import (
    PlannerSpec,
    Setting,
    make_setting,
    resolve_planner,
    run_identity,
    run_key,
    sweep_settings,
)
from pipeline.episodes.tables import evaluation_report, summarize, summary_row, write_evaluation
from pipeline.store.loader import ScenarioStore, store_hash
from pipeline.store.sharding import WHOLE, Shard
from pipeline.store.subset import subset_ids
from pipeline.util.atomic import atomic_path, write_json_atomic
from pipeline.util.defaults import DEFAULT_SWEEP_XY, DEFAULT_SWEEP_YAW
from pipeline.util.input_error import InputError
from pipeline.util.outdir import claim_output_dir, release_output_dir
from pipeline.util.progress import Progress
from pipeline.util.provenance import code_version, fingerprint
from sim.choices import Agents, Dynamics, IdmMode, Protocol, RewardForm, ShiftMode
from sim.idm import IdmParams
from sim.shift import ShiftConfig


def _planner_record(p: PlannerSpec) -> dict:
    """A planner spec in config.json (the sampling keys only when sampled: older runs still resume)."""
    sampled = {} if p.sample_seed is None else {"sample_seed": p.sample_seed, "sample_std": p.sample_std}
    return {"name": p.name, "dynamics": str(p.dynamics), "label": p.display} | sampled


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
    reward: RewardForm | None = None  # the episodes' return under this form, with its training episode ends

    def to_dict(self) -> dict:
        subset = {"subset": str(self.subset)} if self.subset else {}  # absent when unset: older runs still resume
        subset |= {"reward": str(self.reward)} if self.reward else {}
        return subset | {
            "store": str(self.store), "split": self.split,
            "planners": [_planner_record(p) for p in self.planners],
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
    shard: Shard = WHOLE  # this process's part of the scenarios (pipeline/store/sharding.py); default: all
    sample: bool = False  # checkpoints act with a draw of their Beta policy (seeded by `seed`), not its mean
    sample_std: tuple[float, ...] | None = None  # sample: IL checkpoints as PPO's il-mean start at this spread
    reward: RewardForm | None = None  # episodes' `reward`: the return under this form, with its training episode ends

    @property
    def out_dir(self) -> Path:
        """Where this process writes: out, or out/shard-IIIII-of-NNNNN/ for one shard of several."""
        return self.shard.out_dir(self.out)

    def plan(self) -> EvalPlan:
        if not self.planners:
            raise InputError("--planner: name at least one planner")
        specs = []
        seed = self.seed if self.sample else None
        if self.sample_std is not None and not self.sample:
            raise InputError("--sample-std is the spread of a sampled IL policy: it needs --sample")
        for name in self.planners:
            p = resolve_planner(name, self.dynamics, seed, self.sample_std)
            specs.append(PlannerSpec(name, p.dynamics, p.name, seed, getattr(p, "sample_std", None)))
        if self.sweep:
            for y in self.sweep_yaw:  # validate every magnitude before running anything
                ShiftConfig(mode="yaw", max_yaw=math.radians(y))
            for x in self.sweep_xy:
                ShiftConfig(mode="axis", max_xy=x)
            settings = tuple(sweep_settings(self.agents, self.sweep_xy, self.sweep_yaw, self.seed))
        else:
            settings = (make_setting(self.agents, self.shift, self.max_xy, self.max_yaw_deg, self.seed),)
        idm = IdmParams.for_mode(self.idm)
        protocol = Protocol.parse(self.protocol)
        return EvalPlan(self.store, self.split, tuple(specs), settings, self.limit, self.batch, self.sweep, idm,
                        protocol, self.subset, RewardForm.parse(self.reward) if self.reward else None)  # fmt: skip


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
            release_output_dir(out)
            shutil.rmtree(out, ignore_errors=True)
        raise


def report(rows: list[dict], out: Path) -> str:
    return evaluation_report(rows, out)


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
        keep = set(subset_ids(ids, plan.subset, plan.split, plan.store))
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
        record = shard.record(span, len(ids), key, runs=[run_key(p, s) for p, s in runs])
        ids, sharded = ids[span.start : span.stop], {"shard": record}
        key = fingerprint({"run": key, "shard": record})
    out = Path(out)
    claim_output_dir(out, "config.json", key, "an evaluation", complete="timing.json", finish=_finish_eval)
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
        run_dir = out / "runs" / run_key(spec, setting)
        done = run_dir / "summary.json"
        timing = None  # set when this run is simulated now (not resumed)
        if done.is_file():
            table = pq.read_table(run_dir / "episodes.parquet")
        else:
            planner = resolve_planner(spec.name, spec.dynamics, spec.sample_seed, spec.sample_std)
            counter = [0]

            def tick(n: int, _label=f"{spec.slug} {setting.slug}", _counter=counter) -> None:
                _counter[0] += n
                if progress:
                    progress(_label, _counter[0], len(ids))

            start = time.perf_counter()
            table = run_episodes(
                reader,
                plan.split,
                ids,
                planner,
                setting,
                plan.batch,
                device,
                tick,
                spec.name,
                plan.idm,
                plan.protocol,
                plan.reward,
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


def _finish_eval(config: dict) -> str:
    """How to finish an evaluation folder that stopped half way: its own command, whose arguments config.json keeps."""
    planners = ",".join(p["name"] for p in config.get("planners", []))
    head = f"ecd eval --store {config.get('store')} --split {config.get('split')} --planner {planners}"
    return f"{head} ... (the rest of the arguments config.json records)"


def store_dataset(reader: ScenarioStore, split: str) -> dict | None:
    """The split's dataset record in the store manifest (formats, roadgraph points, capacity, WOMD version;
    pipeline.store.ingest_jobs.dataset_info); None for stores made before it was recorded."""
    return reader.manifest["splits"][split].get("dataset")
