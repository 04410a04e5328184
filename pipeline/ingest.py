"""`ecd ingest`: WOMD TFRecords (or, given no source, the embedded default data) -> the store.

The work itself is pipeline/store/ingest_jobs.py (resumable units, atomic shards, manifest last);
this stage chooses the jobs: the given sources into one split, or the default data's train and
val splits.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from pipeline.store.ingest_jobs import IngestConfig, IngestResult
from pipeline.store.ingest_jobs import run as ingest_split
from pipeline.synth.default_data import ensure_default_data
from pipeline.util.defaults import DEFAULT_DATA, DEFAULT_STORE
from pipeline.util.input_error import InputError
from pipeline.util.progress import Progress


@dataclass(frozen=True)
class IngestStageConfig:
    store: IngestConfig  # sources () = the embedded default data (both splits; its split is ignored)
    workers: int = 1
    default_data: Path = DEFAULT_DATA


def run(cfg: IngestStageConfig, progress: Progress | None = None) -> list[IngestResult]:
    """Ingest every job; returns one result per split written."""
    base = cfg.store
    if base.sources:
        jobs = [base]
    else:
        jobs = [replace(base, sources=(str(p),), split=s) for s, p in ensure_default_data(cfg.default_data, progress)]
    results = []
    for job in jobs:
        update = (lambda done, total, _s=job.split: progress(f"ingest {_s}", done, total)) if progress else None
        results.append(ingest_split(job, workers=cfg.workers, progress=update))
    return results


def report(out: Path, results: list[IngestResult]) -> str:
    lines = []
    for r in results:
        state = "manifest written" if r.finalized else "waiting for the other jobs of the array"
        lines.append(
            f"{out}: split={r.split}: {r.num_scenarios} scenarios, {r.num_rejected} rejected, {r.num_shards} shards "
            f"({r.units_done_before} already done), {r.store_bytes / 2**20:.2f} MiB; {state}"
        )
    return "\n".join(lines)


def ensure_store(store: Path, progress: Progress | None = None) -> Path:
    """The default store path is filled from the embedded data on first use; others must exist."""
    if (Path(store) / "manifest.json").is_file():
        return store
    if Path(store) != DEFAULT_STORE:
        raise InputError(f"{store}: not a scenario store (no manifest.json); run `ecd ingest` first")
    print(f"{store}: ingesting the embedded default data first", flush=True)
    run(IngestStageConfig(IngestConfig(sources=(), out=Path(store))), progress)
    return store
