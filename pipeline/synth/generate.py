"""`ecd synth`: simulation runs -> scenarios -> `DIR/{train,val}.tfrecord` + `DIR/summary.json`.

Run r of a split uses the family the split's mix schedules for it (`families[r % len(families)]`
without a mix: pipeline/synth/mix.py) and a network seed derived from (seed, split, r), so train
and val never share a map. Runs are processed in order and the first N scenarios (in run order)
that fit under the mix's class caps are kept, so the output does not depend on `workers`.

An interrupted synth resumes: each finished run leaves its records and a record of what it made
(`DIR/.runs/SPLIT-RUN.json`, written after the records) in the scratch folder, which carries the
config's fingerprint; a re-run with the same config and code simulates only the runs not finished,
and makes the same bytes. Another config starts the scratch afresh.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from pipeline.synth.demand import build_demand
from pipeline.synth.mix import Mix, admit, family_schedule, parse_mix
from pipeline.synth.networks import FAMILIES, build_network
from pipeline.synth.roadgraph import build_roadgraph, signal_lanes
from pipeline.synth.scenarios import MANOEUVRES, WindowConfig, cut_scenarios
from pipeline.synth.sumo import sumo_binary
from pipeline.synth.traffic import SimulationConfig, simulate
from pipeline.util.atomic import atomic_path, write_bytes_atomic, write_json_atomic
from pipeline.util.defaults import SYNTH_MAX_RUNS
from pipeline.util.input_error import InputError
from pipeline.util.provenance import code_version, fingerprint
from pipeline.util.workers import worker_context, worker_init
from pipeline.womd.features import encode_scenario
from pipeline.womd.tfrecord import TFRecordWriter
from sim.intention import INTENTIONS

SPLIT_CODES = {"train": 0, "val": 1}
SUMMARY = "summary.json"
SCRATCH = ".runs"  # finished runs of an unfinished synth (records + RunOutput records) and its fingerprint
# Bumped whenever the same config makes different scenarios (2: geometric velocities), so that
# stale data made by an older ecd is regenerated rather than reused (3: no near-duplicate roadgraph points).
SYNTH_FORMAT = 3


@dataclass(frozen=True)
class SynthConfig:
    """What `ecd synth` makes. Counts are scenarios per split."""

    out: Path
    train: int = 160
    val: int = 80
    families: tuple[str, ...] = FAMILIES
    seed: int = 0
    windows: WindowConfig = field(default_factory=lambda: WindowConfig(windows_per_run=16))
    lane_change_duration_s: float = 3.0
    max_windows_per_run: int = 16  # a run cuts ceil(N / families / sdcs_per_window) windows, at most this many
    max_runs: int = SYNTH_MAX_RUNS  # per split
    mix: str = ""  # the training split's mix spec (pipeline/synth/mix.py; "": uniform, as before mixes)
    val_mix: str = ""  # the validation split's

    def mix_of(self, split: str) -> Mix:
        return parse_mix(self.val_mix if split == "val" else self.mix)

    def schedule(self, split: str) -> list[str]:
        """The family of every run of a split (max_runs of them)."""
        return family_schedule(self.mix_of(split).families(self.families), self.max_runs)

    def validate(self) -> None:
        unknown = [f for f in self.families if f not in FAMILIES]
        if unknown:
            raise InputError(f"unknown network family {unknown[0]!r}; expected some of {', '.join(FAMILIES)}")
        if not self.families:
            raise InputError("--families must name at least one family")
        if self.train <= 0 or self.val <= 0:
            raise InputError(f"--train and --val must be positive, got {self.train} and {self.val}")
        for split in SPLIT_CODES:
            self.mix_of(split).families(self.families)  # a mix that leaves no family: one line

    def to_dict(self) -> dict:
        d = asdict(self)
        d["out"] = str(self.out)
        for key in ("mix", "val_mix"):  # uniform: the record of data made before mixes existed, unchanged
            if not d[key]:
                del d[key]
        return d

    def split_windows(self, count: int) -> WindowConfig:
        """Windows per run for a split of `count` scenarios: enough that one run per family
        suffices (so every family is in every split), capped by max_windows_per_run."""
        per_run = math.ceil(count / len(self.families))
        windows = min(self.max_windows_per_run, math.ceil(per_run / self.windows.sdcs_per_window))
        return replace(self.windows, windows_per_run=max(1, min(windows, self.windows.windows_per_run)))


def duration_s(w: WindowConfig) -> float:
    """Simulated seconds a run needs for its windows (warm-up, windows, 1 s margin)."""
    return w.warmup_s + (w.windows_per_run - 1) * w.window_spacing_s + 9.1 + 1.0


@dataclass(frozen=True)
class RunJob:
    split: str
    run: int
    family: str
    net_seed: int
    windows: WindowConfig
    lane_change_duration_s: float
    scratch: Path  # where the run's TFRecords go


@dataclass
class RunOutput:
    split: str
    run: int
    family: str
    net_seed: int
    params: dict
    records_path: Path  # this run's scenarios as TFRecords (written by the worker: no bulk IPC)
    record_bytes: list[int]  # framed size of each record in records_path, in order
    labels: list[dict]  # of each record
    dropped_overlap: int
    dropped_offroad: int
    windows_without_sdc: int
    capped: int = 0  # records the split's mix left out (over a class cap); set when the split is collected


def network_seed(seed: int, split: str, run: int) -> int:
    """Seed of run `run`'s network: distinct streams per split, so no map is shared."""
    return int(np.random.SeedSequence([seed, SPLIT_CODES[split], run]).generate_state(1)[0])


def _job_record(job: RunJob) -> dict:
    """What makes a run's output: the job less where it writes (as JSON would give it back)."""
    return json.loads(json.dumps({k: v for k, v in asdict(job).items() if k != "scratch"}))


def _run_paths(job: RunJob) -> tuple[Path, Path]:
    """(records, the record of the finished run) in the scratch folder."""
    stem = f"{job.split}-{job.run:04d}"
    return job.scratch / f"{stem}.tfrecord", job.scratch / f"{stem}.json"


def finished_run(job: RunJob) -> RunOutput | None:
    """The output of `job` left by an interrupted synth, or None where the run must be simulated (no
    record, another job's, or records of another length than the record says)."""
    records_path, done_path = _run_paths(job)
    try:
        record = json.loads(done_path.read_text())
        if record["job"] != _job_record(job):
            return None
        out = record["output"]
        if records_path.stat().st_size != sum(out["record_bytes"]):
            return None
        return RunOutput(**out, records_path=records_path)
    except (OSError, ValueError, KeyError, TypeError):
        return None


def simulate_run(job: RunJob) -> RunOutput:
    """Build one network and its demand, simulate, cut scenarios (runs in a worker process); a run an
    interrupted synth finished is read back instead."""
    done = finished_run(job)
    if done is not None:
        return done
    seconds = duration_s(job.windows)
    work = Path(tempfile.mkdtemp(prefix=f"ecd-synth-{job.split}-{job.run:04d}-"))
    try:
        net = build_network(job.family, job.net_seed, work)
        demand = build_demand(net, job.net_seed, seconds, work)
        lanes = signal_lanes(net.net_path)
        roadgraph = build_roadgraph(net.net_path, highway=net.highway)
        sim = SimulationConfig(duration_s=seconds, lane_change_duration_s=job.lane_change_duration_s,
                               seed=job.net_seed % 2**31)  # fmt: skip
        log = simulate(net.net_path, demand.route_files, demand.additional_files, lanes, sim, sumo_binary("sumo"))
        cut = cut_scenarios(log, roadgraph, family=job.family, split=job.split, run=job.run, seed=job.net_seed,
                            cfg=job.windows)  # fmt: skip
        records_path, done_path = _run_paths(job)
        records_path.parent.mkdir(parents=True, exist_ok=True)
        sizes = []
        with TFRecordWriter(records_path) as w:
            for scenario in cut.scenarios:
                data = encode_scenario(scenario)
                w.write(data)
                sizes.append(len(data) + 16)  # 12-byte header + data + 4-byte CRC
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out = RunOutput(
        split=job.split, run=job.run, family=job.family, net_seed=job.net_seed, params=net.params,
        records_path=records_path, record_bytes=sizes, labels=cut.labels,
        dropped_overlap=cut.dropped_overlap, dropped_offroad=cut.dropped_offroad,
        windows_without_sdc=cut.windows_without_sdc,
    )  # fmt: skip
    fields = {k: v for k, v in asdict(out).items() if k not in ("records_path", "capped")}
    write_json_atomic(done_path, {"job": _job_record(job), "output": fields})  # after the records: the run is done
    return out


def _jobs(split: str, count: int, cfg: SynthConfig, start: int, n: int) -> list[RunJob]:
    """Runs start..start+n-1 of a split (at most max_runs in all)."""
    windows, families = cfg.split_windows(count), cfg.schedule(split)
    return [
        RunJob(split, r, families[r], network_seed(cfg.seed, split, r), windows, cfg.lane_change_duration_s,
               cfg.out / SCRATCH)
        for r in range(start, min(start + n, cfg.max_runs))
    ]  # fmt: skip


def _first_wave(split: str, count: int, cfg: SynthConfig, workers: int) -> list[RunJob]:
    """As many runs as a drop-free split needs (at least one per worker)."""
    windows = cfg.split_windows(count)
    return _jobs(
        split, count, cfg, 0, max(math.ceil(count / (windows.windows_per_run * windows.sdcs_per_window)), workers)
    )


def _collect(
    split: str, count: int, cfg: SynthConfig, pool, progress, first: tuple[list[RunJob], Iterator]
) -> list[tuple[RunOutput, list[int]]]:
    """(RunOutput, indices of its kept records) of `split` in run order until `count` scenarios
    are kept; scenarios over the mix's class caps and beyond `count` are left out.

    `first` is the already submitted first wave (its jobs and results iterator); later waves
    (needed only after drops or caps) submit one run per worker.
    """
    workers = max(1, getattr(pool, "_max_workers", 1))
    limits, taken = cfg.mix_of(split).limits(count), {}
    outputs: list[tuple[RunOutput, list[int]]] = []
    have = 0
    jobs, results = first
    while True:
        for out in results:  # in run order, whatever order the workers finish in
            if have >= count:
                break
            admitted = admit(out.labels, limits, taken)
            out.capped = len(out.labels) - len(admitted)
            kept = admitted[: count - have]
            outputs.append((out, kept))
            have += len(kept)
            if progress:
                progress(split, have, count)
        if have >= count:
            return outputs
        run = jobs[-1].run + 1 if jobs else 0
        if run >= cfg.max_runs:
            capped = f" (the mix's caps left out {sum(o.capped for o, _ in outputs)})" if limits else ""
            raise InputError(
                f"split {split}: only {have} of {count} scenarios after {run} simulation runs{capped}; "
                "raise --max-runs or lower the count"
            )
        jobs = _jobs(split, count, cfg, run, workers)
        results = pool.map(simulate_run, jobs) if pool else map(simulate_run, jobs)


def synth_fingerprint(cfg: SynthConfig) -> str:
    return fingerprint({"config": cfg.to_dict(), "code": code_version().get("package"), "format": SYNTH_FORMAT})


def synth_is_current(cfg: SynthConfig) -> bool:
    """cfg.out holds both splits made by this config and this synth format."""
    path = cfg.out / SUMMARY
    if not path.is_file() or not all((cfg.out / f"{s}.tfrecord").is_file() for s in SPLIT_CODES):
        return False
    try:
        return json.loads(path.read_text()).get("fingerprint") == synth_fingerprint(cfg)
    except (OSError, ValueError):
        return False


def synth(cfg: SynthConfig, workers: int = 1, progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Generate both splits; returns the summary (also written to DIR/summary.json, last)."""
    cfg.validate()
    sumo_binary("sumo")  # fail early with a clear message when SUMO is missing
    try:
        cfg.out.mkdir(parents=True, exist_ok=True)
        probe = cfg.out / ".ecd-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"{cfg.out}: output directory is not writable ({exc.strerror})") from None
    summary_path = cfg.out / SUMMARY
    key = synth_fingerprint(cfg)
    if synth_is_current(cfg):
        return json.loads(summary_path.read_text())  # already made with the same config: nothing to do
    _open_scratch(cfg.out / SCRATCH, key)
    pool = (
        ProcessPoolExecutor(max_workers=workers, mp_context=worker_context(), initializer=worker_init)
        if workers > 1
        else None
    )
    try:
        # Submit the first waves of both splits before reading any result, so that no worker idles
        # at the boundary between splits (a single worker evaluates lazily and stops when full).
        first = {}
        for split in SPLIT_CODES:
            jobs = _first_wave(split, getattr(cfg, split), cfg, workers)
            first[split] = (jobs, pool.map(simulate_run, jobs) if pool else map(simulate_run, jobs))
        outputs = {
            split: _collect(split, getattr(cfg, split), cfg, pool, progress, first[split]) for split in SPLIT_CODES
        }
    finally:
        if pool:
            pool.shutdown(cancel_futures=True)
    summary: dict = {"fingerprint": key, "config": cfg.to_dict(), "code_version": code_version(), "splits": {}}
    for split, kept_runs in outputs.items():
        path = cfg.out / f"{split}.tfrecord"
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            for out, kept in kept_runs:  # the kept records of each run, framed bytes copied as they are
                f.write(_records(out, kept))
        outs = [out for out, _ in kept_runs]
        labels = [out.labels[i] for out, kept in kept_runs for i in kept]
        dropped = sum(o.dropped_overlap + o.dropped_offroad for o in outs)
        summary["splits"][split] = {
            "file": path.name,
            "bytes": path.stat().st_size,
            "scenarios": len(labels),
            "runs": len(outs),
            "per_family": dict(sorted(Counter(lab["family"] for lab in labels).items())),
            "manoeuvres": {m: sum(lab["manoeuvre"] == m for lab in labels) for m in MANOEUVRES},
            "intentions": {c: sum(lab["intention"] == c for lab in labels) for c in INTENTIONS},
            "dropped_overlap": sum(o.dropped_overlap for o in outs),
            "dropped_offroad": sum(o.dropped_offroad for o in outs),
            "drop_rate": dropped / max(dropped + len(labels), 1),
            "networks": [{"run": o.run, "family": o.family, "net_seed": o.net_seed, "params": o.params} for o in outs],
            "scenarios_list": labels,
        }
        mix = cfg.mix_of(split)
        if not mix.is_uniform:  # (uniform: the summary of data made before mixes, unchanged)
            summary["splits"][split] |= {"mix": mix.spec(), "capped": sum(o.capped for o in outs)}
    write_json_atomic(summary_path, summary)
    shutil.rmtree(cfg.out / SCRATCH, ignore_errors=True)
    return summary


def _open_scratch(scratch: Path, key: str) -> None:
    """Keep the finished runs of an interrupted synth of the same fingerprint; start afresh otherwise."""
    stamp = scratch / "fingerprint"
    try:
        same = stamp.read_text() == key
    except OSError:
        same = False
    if not same:
        shutil.rmtree(scratch, ignore_errors=True)
        scratch.mkdir(parents=True)
        write_bytes_atomic(stamp, key.encode())


def _records(out: RunOutput, kept: list[int]) -> bytes:
    """The framed bytes of a run's records at indices `kept` (in order)."""
    data = out.records_path.read_bytes()
    starts = np.concatenate([[0], np.cumsum(out.record_bytes)])
    return b"".join(data[starts[i] : starts[i + 1]] for i in kept)


def summary_table(summary: dict) -> str:
    """Per-family counts, drop rate and manoeuvre mix as text."""
    lines = []
    for split, s in summary["splits"].items():
        fam = ", ".join(f"{k} {v}" for k, v in s["per_family"].items())
        man = ", ".join(f"{k} {v}" for k, v in s["manoeuvres"].items() if v)
        intent = ", ".join(f"{k} {v}" for k, v in s.get("intentions", {}).items() if v)
        mix = f"; mix {s['mix']} (left out {s['capped']} over its caps)" if s.get("mix") else ""
        lines.append(
            f"{split}: {s['scenarios']} scenarios from {s['runs']} networks ({fam}); dropped {s['dropped_overlap']} "
            f"overlap + {s['dropped_offroad']} offroad (drop rate {100 * s['drop_rate']:.1f} %); manoeuvres: {man}"
            + (f"; intention classes: {intent}" if intent else "")
            + mix
        )
    return "\n".join(lines)
