"""`ecd ingest`: WOMD TFRecords -> Parquet scenario store (one row per scenario).

Layout written (docs/store.md):
    STORE/scenarios/split=<split>/part-<file>-<chunk>.parquet   one unit of work each
    STORE/_ingest/split=<split>/job-<i>-of-<n>.plan.json        config + inputs of a job
    STORE/_ingest/split=<split>/job-<i>-of-<n>.json             what a finished job wrote
    STORE/rejects/split=<split>.jsonl                           records skipped by --skip-bad
    STORE/manifest.json                                         written last, per split

A unit is up to `records_per_shard` consecutive records of one input file; its shard is
written to a temp name and renamed, with its rejects in the Parquet footer metadata. A unit
whose shard exists is done, so a killed run resumes where it stopped and gives the same bytes.
Multi-machine ingest is a job array: job i of n takes the input files with index % n == i.
"""

from __future__ import annotations

import json
import shutil
import sys
from collections.abc import Callable
from concurrent.futures import FIRST_EXCEPTION, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.store.schema import SCHEMA, SCHEMA_VERSION, rows_to_table, scenario_row
from pipeline.store.segments import SegmentConfig
from pipeline.util import lock
from pipeline.util.atomic import WriteError, atomic_path, remove_stale_temps, write_json_atomic
from pipeline.util.input_error import InputError, RecordLocation
from pipeline.util.provenance import code_version, fingerprint
from pipeline.util.workers import worker_context, worker_init
from pipeline.womd.capacity import WOMD_CAPACITIES, check_capacity
from pipeline.womd.features import fallback_scenario_id
from pipeline.womd.record_formats import decode_record
from pipeline.womd.tfrecord import Compression, RecordSpan, expand_sources, open_records, read_span, scan_records

MANIFEST = "manifest.json"
SPLITS = ("train", "val", "test")
_META_UNIT = b"ecd.unit"
_META_REJECTS = b"ecd.rejects"


@dataclass(frozen=True)
class IngestConfig:
    """Everything that determines the store's content (workers do not: any count gives the same bytes)."""

    sources: tuple[str, ...]
    out: Path
    split: str = "train"
    shard_index: int = 0
    num_shards: int = 1
    records_per_shard: int = 64
    skip_bad: bool = False
    compression: Compression = Compression.AUTO
    segments: SegmentConfig = field(default_factory=SegmentConfig)
    row_group_size: int = 16
    parquet_compression: str = "zstd"
    parquet_compression_level: int = 3
    # Roadgraph points per scenario (20,000 as WOMD v1.0-v1.1, 30,000 as v1.2+); None: a tf.Example's
    # own R, and SCENARIO_DEFAULT_CAPACITY for Scenario protos (pipeline/womd/capacity.py).
    roadgraph_points: int | None = None

    def validate(self) -> None:
        if self.split not in SPLITS:
            raise InputError(f"unknown split {self.split!r}; expected one of {', '.join(SPLITS)}")
        if self.num_shards < 1 or not 0 <= self.shard_index < self.num_shards:
            raise InputError(f"--shard-index must be in [0, --num-shards), got {self.shard_index} of {self.num_shards}")
        if self.records_per_shard < 1 or self.row_group_size < 1:
            raise InputError("--records-per-shard and --row-group-size must be positive")
        if self.segments.route_epsilon < 0 or self.segments.edge_epsilon < 0 or self.segments.max_segment_length < 0:
            raise InputError("RDP tolerances and --max-segment-length must be >= 0")
        check_capacity(self.roadgraph_points)

    def content_config(self) -> dict:
        """The part of the config that defines shard content (recorded, compared on resume)."""
        return {
            "split": self.split, "records_per_shard": self.records_per_shard, "skip_bad": self.skip_bad,
            "compression": self.compression.value, "segments": self.segments.to_dict(),
            "row_group_size": self.row_group_size, "parquet_compression": self.parquet_compression,
            "parquet_compression_level": self.parquet_compression_level, "schema_version": SCHEMA_VERSION,
            "roadgraph_points": self.roadgraph_points,
        }  # fmt: skip


@dataclass(frozen=True)
class Unit:
    """Records [first, first + len(spans)) of input file `file_index`, written as one shard."""

    file_index: int
    chunk: int
    path: str
    spans: tuple[RecordSpan, ...]
    tail_error: InputError | None  # a truncation found by the scan right after these spans

    @property
    def shard_name(self) -> str:
        return f"part-{self.file_index:05d}-{self.chunk:05d}.parquet"


@dataclass
class IngestResult:
    """What `run` did (for the CLI's summary line)."""

    split: str
    num_scenarios: int
    num_rejected: int
    num_shards: int
    units_done_before: int
    store_bytes: int
    finalized: bool
    manifest: dict | None


def split_dir(store: Path, split: str) -> Path:
    return store / "scenarios" / f"split={split}"


def _state_dir(store: Path, split: str) -> Path:
    return store / "_ingest" / f"split={split}"


def _job_name(index: int, count: int) -> str:
    return f"job-{index:04d}-of-{count:04d}"


def _locks_dir(store: Path) -> Path:
    """STORE/_locks/: the writer locks (pipeline/util/lock.py), outside every folder a restart removes."""
    return Path(store) / "_locks"


def _job_lock(store: Path, split: str, index: int, count: int) -> Path:
    """The lock of one ingest job of a split: jobs of one array write side by side, one process per job."""
    return _locks_dir(store) / f"split={split}.{_job_name(index, count)}.lock"


def _other_writers(store: Path, mine: Path) -> list[str]:
    """The live holders of the store's other ingest locks (other jobs or splits being written now)."""
    folder = _locks_dir(store)
    held = [(p, lock.holder_of(p)) for p in sorted(folder.glob("split=*.lock"))] if folder.is_dir() else []
    return [f"{p.name.removesuffix('.lock')} ({h.describe()})" for p, h in held if h is not None and p != mine]


def read_manifest(store: Path) -> dict | None:
    path = Path(store) / MANIFEST
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: unreadable store manifest ({exc})") from None


def _plan(cfg: IngestConfig, files: list[Path]) -> dict:
    inputs = [
        {"file_index": i, "path": str(p), "bytes": p.stat().st_size}
        for i, p in enumerate(files)
        if i % cfg.num_shards == cfg.shard_index
    ]
    return {"config": cfg.content_config(), "all_inputs": [str(p) for p in files], "inputs": inputs,
            "shard_index": cfg.shard_index, "num_shards": cfg.num_shards}  # fmt: skip


def _check_or_write_plan(cfg: IngestConfig, plan: dict) -> None:
    """A resumed job must have the same plan; a different one would mix two stores."""
    manifest = read_manifest(cfg.out)
    if manifest and cfg.split in manifest.get("splits", {}):
        done = manifest["splits"][cfg.split]
        if done.get("plan_fingerprints", {}).get(_job_name(cfg.shard_index, cfg.num_shards)) != fingerprint(plan):
            raise InputError(
                f"{cfg.out}: split '{cfg.split}' already exists with other inputs or settings; "
                "ingest into a new --out (nothing was changed)"
            )
    path = _state_dir(cfg.out, cfg.split) / f"{_job_name(cfg.shard_index, cfg.num_shards)}.plan.json"
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            old = None
        if old == plan:
            return  # resume
        # An unfinished ingest of this split with other inputs or options (e.g. it failed on a bad
        # record and is re-run with --skip-bad or a fixed file): start this split over. Finished
        # splits are in the manifest and never touched.
        # This job's lock is ours, so the earlier writer of this job is gone; other jobs of the split may not be.
        diff = next((k for k in ("all_inputs", "inputs", "config") if (old or {}).get(k) != plan.get(k)), "plan")
        mine = _job_lock(cfg.out, cfg.split, cfg.shard_index, cfg.num_shards)
        busy = [w for w in _other_writers(cfg.out, mine) if w.startswith(f"split={cfg.split}.")]
        if busy:
            raise InputError(f"{cfg.out}: split '{cfg.split}' is being written by {busy[0]} with another plan; "
                             "wait for it to finish, or ingest into another --out (nothing was changed)")  # fmt: skip
        dropped = len(list(split_dir(cfg.out, cfg.split).glob("part-*.parquet")))
        print(f"{cfg.out}: an unfinished ingest of split '{cfg.split}' (its writer is gone) used different {diff}: "
              f"starting the split over, dropping its {dropped} finished shards (to keep them instead, stop now and "
              "re-run that earlier command: it resumes)", file=sys.stderr)  # fmt: skip
        shutil.rmtree(_state_dir(cfg.out, cfg.split), ignore_errors=True)
        shutil.rmtree(split_dir(cfg.out, cfg.split), ignore_errors=True)
    write_json_atomic(path, plan)


def _scan(job: tuple[int, str, Compression]) -> tuple[int, list[RecordSpan], InputError | None]:
    index, path, compression = job
    spans, error = scan_records(path, compression)
    return index, spans, error


def _units(scans: list[tuple[int, str, list[RecordSpan], InputError | None]], per_shard: int) -> list[Unit]:
    units = []
    for file_index, path, spans, error in scans:
        chunks = [tuple(spans[i : i + per_shard]) for i in range(0, len(spans), per_shard)] or [()]
        for c, chunk in enumerate(chunks):
            units.append(Unit(file_index, c, path, chunk, error if c == len(chunks) - 1 else None))
    return units


def _reject(location: RecordLocation, err: InputError) -> dict:
    return {"file": location.path, "record": location.record, "offset": location.offset,
            "feature": err.feature, "error": err.reason}  # fmt: skip


def process_unit(unit: Unit, cfg: IngestConfig) -> tuple[str, int, int]:
    """Decode, validate and convert a unit's records; write its shard atomically.

    Returns (shard name, rows, rejects). Raises InputError on the first bad record unless
    cfg.skip_bad, in which case bad records are listed in the shard's footer metadata.
    """
    rows, rejects = [], []
    formats: dict[str, int] = {}
    if unit.spans:
        with open_records(unit.path, cfg.compression) as f:
            for span in unit.spans:
                where = RecordLocation(unit.path, span.index, span.offset)
                try:
                    data = read_span(f, unit.path, span)
                    fallback = fallback_scenario_id(unit.path, span.index)
                    scenario, kind = decode_record(data, fallback, cfg.roadgraph_points)
                    rows.append(scenario_row(scenario, unit.path, span.index, cfg.segments))
                    formats[kind] = formats.get(kind, 0) + 1
                except InputError as err:
                    err = err if err.location is not None else err.at(where)
                    if not cfg.skip_bad:
                        raise err from None
                    rejects.append(_reject(err.location or where, err))
    if unit.tail_error is not None:
        if not cfg.skip_bad:
            raise unit.tail_error
        rejects.append(_reject(unit.tail_error.location or RecordLocation(unit.path), unit.tail_error))
    table = rows_to_table(rows)
    meta = {
        _META_UNIT: json.dumps(
            {
                "file_index": unit.file_index,
                "chunk": unit.chunk,
                "path": unit.path,
                "first_record": unit.spans[0].index if unit.spans else None,
                "num_records": len(unit.spans),
                "formats": formats,
                "roadgraph_points": sorted({r["num_roadgraph_points"] for r in rows}),
            },
            sort_keys=True,
        ).encode(),
        _META_REJECTS: json.dumps(rejects, sort_keys=True).encode(),
    }
    table = table.replace_schema_metadata(meta)
    target = split_dir(cfg.out, cfg.split) / unit.shard_name
    with atomic_path(target) as tmp:
        pq.write_table(
            table, tmp, row_group_size=cfg.row_group_size, compression=cfg.parquet_compression,
            compression_level=cfg.parquet_compression_level, use_dictionary=["scenario_id", "source_file"],
            write_statistics=["scenario_id", "num_objects", "num_valid_current"],
            use_byte_stream_split=[f.name for f in SCHEMA if _is_float_list(f)],
            write_page_checksum=True,  # readers verify every page's CRC: a flipped byte is an error, not data
        )  # fmt: skip
    return unit.shard_name, len(rows), len(rejects)


def _is_float_list(f: pa.Field) -> bool:
    return pa.types.is_list(f.type) and pa.types.is_float32(f.type.value_type)


def _shard_record(path: Path) -> dict:
    md = pq.read_metadata(path)
    kv = md.metadata or {}
    return {
        "path": str(path.relative_to(path.parent.parent.parent)),
        "rows": md.num_rows,
        "bytes": path.stat().st_size,
        "unit": json.loads(kv[_META_UNIT]),
        "rejects": json.loads(kv[_META_REJECTS]),
    }


def run(cfg: IngestConfig, workers: int = 1, progress: Callable[[int, int], None] | None = None) -> IngestResult:
    """Ingest this job's share of cfg.sources. `progress(done_records, total_records)` is optional.

    A run that fails before any shard of its split exists leaves nothing behind (its plan and
    folders are removed; a store folder it created too); one that fails later keeps its finished
    shards for the resume."""
    store_existed = Path(cfg.out).exists()
    if cfg.out.exists() and not cfg.out.is_dir():
        raise InputError(f"{cfg.out}: --out names a file, not a store directory (nothing was changed)")
    mine = _job_lock(cfg.out, cfg.split, cfg.shard_index, cfg.num_shards)
    lock_existed = mine.exists()
    job = f"split '{cfg.split}' of {cfg.out}" + (
        "" if cfg.num_shards == 1 else f" (job {cfg.shard_index} of {cfg.num_shards})"
    )
    lock.acquire(mine, job, "wait for it to finish (the same command then finds the split done), or ingest into "
                 "another --out; nothing was changed")  # fmt: skip
    try:
        return _run(cfg, workers, progress)
    except BaseException:
        shards = split_dir(cfg.out, cfg.split)
        in_manifest = cfg.split in ((read_manifest(cfg.out) or {}).get("splits", {}) if Path(cfg.out).is_dir() else {})
        if not in_manifest and not (shards.is_dir() and any(shards.glob("part-*.parquet"))):
            if not store_existed and not _other_writers(cfg.out, mine):
                lock.release(mine)
                shutil.rmtree(cfg.out, ignore_errors=True)
            elif Path(cfg.out).is_dir():  # only this job's plan; the others of a job array keep theirs
                state = _state_dir(cfg.out, cfg.split)
                (state / f"{_job_name(cfg.shard_index, cfg.num_shards)}.plan.json").unlink(missing_ok=True)
                lock.release(mine, remove=not lock_existed)
                for folder in (state, shards, state.parent, shards.parent, mine.parent):
                    if folder.is_dir() and not any(folder.iterdir()):
                        folder.rmdir()
        raise
    finally:
        lock.release(mine)


def _run(cfg: IngestConfig, workers: int, progress: Callable[[int, int], None] | None) -> IngestResult:
    cfg.validate()
    files = expand_sources(list(cfg.sources))
    for path in files:  # before anything is written: an empty or unreadable input changes nothing
        try:
            with open(path, "rb") as f:
                empty = not f.read(1)
        except OSError as exc:
            raise InputError(f"{path}: cannot read the input file ({exc.strerror}); nothing was changed") from None
        if empty:
            raise InputError(f"{path}: empty file, no records (a split of 0 scenarios is refused; nothing was changed)")
    plan = _plan(cfg, files)
    _check_or_write_plan(cfg, plan)
    out_dir = split_dir(cfg.out, cfg.split)
    out_dir.mkdir(parents=True, exist_ok=True)
    mine = [(item["file_index"], item["path"]) for item in plan["inputs"]]
    for file_index, _ in mine:
        remove_stale_temps(out_dir, prefix=f"part-{file_index:05d}-")

    pool = (
        ProcessPoolExecutor(max_workers=workers, mp_context=worker_context(), initializer=worker_init)
        if workers > 1
        else None
    )
    try:
        scan_jobs = [(i, p, cfg.compression) for i, p in mine]
        scanned = list(pool.map(_scan, scan_jobs)) if pool else [_scan(j) for j in scan_jobs]
        scans = []
        for (i, path), (_, spans, error) in zip(mine, scanned, strict=True):
            if error is not None and not cfg.skip_bad:
                raise error
            scans.append((i, path, spans, error))
        units = _units(scans, cfg.records_per_shard)
        todo = [u for u in units if not (out_dir / u.shard_name).is_file()]
        total = sum(len(u.spans) for u in units)
        done = total - sum(len(u.spans) for u in todo)
        if progress:
            progress(done, total)
        if pool:
            futures: dict[Future, Unit] = {pool.submit(process_unit, u, cfg): u for u in todo}
            pending = set(futures)
            while pending:
                finished, pending = wait(pending, return_when=FIRST_EXCEPTION)
                for fut in finished:
                    if fut.exception() is not None:
                        for other in pending:
                            other.cancel()
                        raise fut.exception()  # type: ignore[misc]
                    done += len(futures[fut].spans)
                    if progress:
                        progress(done, total)
        else:
            for u in todo:
                process_unit(u, cfg)
                done += len(u.spans)
                if progress:
                    progress(done, total)
    except BrokenProcessPool:
        raise InputError(
            f"{cfg.out}: an ingest worker process died (killed, or out of memory?) while writing split "
            f"'{cfg.split}'; the finished shards are kept: re-run the same command to resume"
        ) from None
    except WriteError as exc:  # a full disk (or quota, read-only...): say how much the rest needs
        raise exc.needing(_space_needed(out_dir, units)) from None
    finally:
        if pool:
            pool.shutdown(wait=True, cancel_futures=True)

    shards = [_shard_record(out_dir / u.shard_name) for u in units]
    inputs = [
        {**item, "records": len(spans), "truncated": error is not None}
        for item, (_, _, spans, error) in zip(plan["inputs"], scans, strict=True)
    ]
    job = {"plan_fingerprint": fingerprint(plan), "inputs": inputs, "shards": shards}
    write_json_atomic(_state_dir(cfg.out, cfg.split) / f"{_job_name(cfg.shard_index, cfg.num_shards)}.json", job)
    manifest = _finalize(cfg)
    return IngestResult(
        split=cfg.split,
        num_scenarios=sum(s["rows"] for s in shards),
        num_rejected=sum(len(s["rejects"]) for s in shards),
        num_shards=len(shards),
        units_done_before=len(units) - len(todo),
        store_bytes=sum(s["bytes"] for s in shards),
        finalized=manifest is not None,
        manifest=manifest,
    )


def _space_needed(out_dir: Path, units: list[Unit]) -> str | None:
    """The space the shards still to write need at the mean size of the finished ones, as "about
    N MiB more needed for M shards" (None before any shard is finished)."""
    sizes = [p.stat().st_size for u in units if (p := out_dir / u.shard_name).is_file()]
    left = len(units) - len(sizes)
    if not sizes or not left:
        return None
    return f"about {left * sum(sizes) / len(sizes) / 2**20:.1f} MiB more needed for {left} shards"


def dataset_info(shards: list[dict], roadgraph_points: int | None) -> dict:
    """What a split was made from: record formats, roadgraph points per scenario, the WOMD version
    that capacity belongs to. `capacity` is the one R of every scenario (None when they differ, as
    in generated data, whose roadgraphs are cropped per scenario)."""
    formats: dict[str, int] = {}
    points: set[int] = set()
    for s in shards:
        for kind, n in s["unit"].get("formats", {}).items():
            formats[kind] = formats.get(kind, 0) + n
        points.update(s["unit"].get("roadgraph_points", []))
    capacity = roadgraph_points or (next(iter(points)) if len(points) == 1 else None)
    return {
        "formats": dict(sorted(formats.items())),
        "roadgraph_points": {"min": min(points, default=None), "max": max(points, default=None)},
        "capacity": capacity,
        "womd_version": WOMD_CAPACITIES.get(capacity) if capacity else None,
    }


def _finalize(cfg: IngestConfig) -> dict | None:
    """When every job of the array has finished: check ids, write rejects and the manifest (under the
    store's manifest lock: jobs and splits finishing at once each add their entry, none is lost)."""
    path = _locks_dir(cfg.out) / "manifest.lock"
    lock.acquire(path, f"the manifest of {cfg.out}", "", wait=True)
    try:
        return _finalize_locked(cfg)
    finally:
        lock.release(path)


def _finalize_locked(cfg: IngestConfig) -> dict | None:
    state = _state_dir(cfg.out, cfg.split)
    jobs = []
    for i in range(cfg.num_shards):
        name = _job_name(i, cfg.num_shards)
        path = state / f"{name}.json"
        if not path.is_file():
            return None
        jobs.append((name, json.loads(path.read_text())))
    shards = sorted((s for _, j in jobs for s in j["shards"]), key=lambda s: s["path"])
    inputs = sorted((x for _, j in jobs for x in j["inputs"]), key=lambda x: x["file_index"])
    rejects = [r for s in shards for r in s["rejects"]]
    seen: dict[str, str] = {}
    for s in shards:
        ids = pq.read_table(cfg.out / s["path"], columns=["scenario_id", "source_file", "source_record"])
        for sid, src, rec in zip(*(ids.column(c).to_pylist() for c in ids.column_names), strict=True):
            if sid in seen:
                raise InputError(
                    f"{src}: record {rec}: duplicate scenario id {sid!r} (first seen in {seen[sid]}); "
                    "the store keeps its shards but has no manifest for this split"
                )
            seen[sid] = f"{src} record {rec}"
    rejects_path = Path("rejects") / f"split={cfg.split}.jsonl"
    with atomic_path(cfg.out / rejects_path) as tmp:
        tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in rejects))
    entry = {
        "num_scenarios": len(seen),
        "num_rejected": len(rejects),
        "num_bytes": sum(s["bytes"] for s in shards),
        "shards": [{k: s[k] for k in ("path", "rows", "bytes")} for s in shards],
        "inputs": inputs,
        "input_bytes": sum(x["bytes"] for x in inputs),
        "rejects_report": str(rejects_path),
        "config": cfg.content_config(),
        "dataset": dataset_info(shards, cfg.roadgraph_points),
        "num_jobs": cfg.num_shards,
        "plan_fingerprints": {name: j["plan_fingerprint"] for name, j in jobs},
        "code_version": code_version(),
    }
    manifest = read_manifest(cfg.out) or {
        "format": "ecd-scenario-store",
        "schema_version": SCHEMA_VERSION,
        "splits": {},
    }
    manifest["splits"][cfg.split] = entry
    manifest["schema"] = {f.name: str(f.type) for f in SCHEMA}
    write_json_atomic(cfg.out / MANIFEST, manifest)
    return manifest
