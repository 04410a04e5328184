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
from pipeline.episodes.eval_config import EvalConfig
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
from pipeline.util.input_error import InputError
from pipeline.util.outdir import claim_output_dir, release_output_dir
from pipeline.util.progress import Progress
from pipeline.util.provenance import code_version, fingerprint
from sim.choices import Protocol, RewardForm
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


def plan(cfg: EvalConfig) -> EvalPlan:
    """The planners and settings an EvalConfig names, resolved and checked."""
    if not cfg.planners:
        raise InputError("--planners: name at least one planner")
    specs = []
    seed = cfg.seed if cfg.sample else None
    if cfg.sample_std is not None and not cfg.sample:
        raise InputError("--sample-std is the spread of a sampled IL policy: it needs --sample")
    for name in cfg.planners:
        p = resolve_planner(name, cfg.dynamics, seed, cfg.sample_std)
        specs.append(PlannerSpec(name, p.dynamics, p.name, seed, getattr(p, "sample_std", None)))
    if cfg.sweep:
        for y in cfg.sweep_yaw:  # validate every magnitude before running anything
            ShiftConfig(mode="yaw", max_yaw=math.radians(y))
        for x in cfg.sweep_xy:
            ShiftConfig(mode="axis", max_xy=x)
        settings = tuple(sweep_settings(cfg.agents, cfg.sweep_xy, cfg.sweep_yaw, cfg.seed))
    else:
        settings = (make_setting(cfg.agents, cfg.shift, cfg.max_xy, cfg.max_yaw_deg, cfg.seed),)
    idm = IdmParams.for_mode(cfg.idm)
    protocol = Protocol.parse(cfg.protocol)
    return EvalPlan(cfg.store, cfg.split, tuple(specs), settings, cfg.limit, cfg.batch, cfg.sweep, idm,
                    protocol, cfg.subset, RewardForm.parse(cfg.reward) if cfg.reward else None)  # fmt: skip


def run(cfg: EvalConfig, progress: Progress | None = None) -> list[dict]:
    """Evaluate into cfg.out (resuming finished runs); returns the summary rows.

    A run that fails (a damaged store shard, Ctrl-C) before any (planner, setting) finished leaves
    no folder behind when it created cfg.out; later failures keep the finished runs for a resume."""
    out = cfg.out_dir
    existed = out.exists()
    try:
        return evaluate(plan(cfg), out, cfg.device, progress, cfg.shard)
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
    claim_output_dir(out, "config.json", key, "an evaluation", complete="timing.json",
                     finish=lambda _old: _finish_eval(out))  # fmt: skip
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


def _finish_eval(out: Path) -> str:
    """How to finish an evaluation folder that stopped half way: its own options, from its config.json."""
    return f"ecd eval --config {out / 'config.json'} --out {out}"


def store_dataset(reader: ScenarioStore, split: str) -> dict | None:
    """The split's dataset record in the store manifest (formats, roadgraph points, capacity, WOMD version;
    pipeline.store.ingest_jobs.dataset_info); None for stores made before it was recorded."""
    return reader.manifest["splits"][split].get("dataset")
