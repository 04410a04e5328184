"""`ecd inspect`: counts, sizes, agent/type statistics and the manifest summary of a store."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa

from pipeline.store.blob import decode_blob_column
from pipeline.store.loader import padded_list, read_shard, read_store_manifest
from pipeline.store.schema import SCHEMA
from pipeline.util.input_error import InputError
from pipeline.util.progress import Progress, report
from sim.scenario import ObjectType

_TYPE_NAMES = {t.value: t.name.lower() for t in ObjectType if t is not ObjectType.UNSET}


def _mib(n: int) -> str:
    return f"{n / 2**20:.2f} MiB"


def _roadgraph_counts(path: Path, split: str) -> tuple[list[str], list[int], np.ndarray, np.ndarray]:
    """Per scenario of one shard: ids, SDC slots, valid points (n,), valid points by type (n, 20)."""
    t = read_shard(path, split, ["scenario_id", "sdc_index", "num_roadgraph_points", "rg_type", "rg_valid"])
    width = int(max(t.column("num_roadgraph_points").to_pylist(), default=0))
    types, _ = decode_blob_column(t.column("rg_type"), np.int64, width, -1)
    valid, _ = decode_blob_column(t.column("rg_valid"), np.bool_, width, False)
    by_type = np.stack([((types == k) & valid).sum(1) for k in range(20)], axis=1) if width else np.zeros((0, 20))
    return t.column("scenario_id").to_pylist(), t.column("sdc_index").to_pylist(), valid.sum(1), by_type


def verify(store: Path, progress: Progress | None = None) -> str:
    """Read every column of every listed shard, verifying its page checksums, and compare each
    shard's size and row count with the manifest. One line of result; damage is an InputError."""
    manifest = read_store_manifest(store)
    shards = [(name, s) for name, entry in sorted(manifest["splits"].items()) for s in entry["shards"]]
    rows = 0
    for k, (split, shard) in enumerate(shards):
        path = Path(store) / shard["path"]
        table = read_shard(path, split, SCHEMA.names)
        size = path.stat().st_size
        if size != shard["bytes"] or table.num_rows != shard["rows"]:
            raise InputError(
                f"{path}: split '{split}': {size} bytes and {table.num_rows} rows, the manifest says {shard['bytes']} "
                f"and {shard['rows']}; the store is damaged: ingest the split again into a new store "
                f"(`ecd ingest SOURCES --out NEW_STORE --split {split}`)"
            )
        rows += table.num_rows
        report(progress, "verify", k + 1, len(shards))
    return f"verified {len(shards)} shards, {rows} scenarios: every page checksum, size and row count matches"


def describe_scenarios(store: Path, split: str | None = None) -> str:
    """One line per scenario: id, SDC slot, valid objects at t = 10, valid roadgraph points by type."""
    manifest = read_store_manifest(store)
    lines = []
    for name, entry in sorted(manifest["splits"].items()):
        if split is not None and name != split:
            continue
        lines += [f"split={name}", "| scenario | SDC slot | valid objects at t = 10 | roadgraph points (type: count) |",
                  "|---|---|---|---|"]  # fmt: skip
        for shard in entry["shards"]:
            path = Path(store) / shard["path"]
            ids, sdc, _, by_type = _roadgraph_counts(path, name)
            now = read_shard(path, name, ["num_valid_current"]).column(0).to_pylist()
            for i, sid in enumerate(ids):
                types = ", ".join(f"{k}: {int(n)}" for k, n in enumerate(by_type[i]) if n)
                lines.append(f"| {sid} | {sdc[i]} | {now[i]} | {types} |")
    if split is not None and not lines:
        raise InputError(f"{store}: no split {split!r} (the store has {', '.join(sorted(manifest['splits']))})")
    return "\n".join(lines)


def describe(store: Path) -> str:
    """A human-readable multi-line summary of the store."""
    manifest = read_store_manifest(store)
    lines = [f"store {store}  (format {manifest.get('format')}, schema v{manifest.get('schema_version')})"]
    for split, entry in sorted(manifest["splits"].items()):
        files = [str(store / s["path"]) for s in entry["shards"]]
        ratio = entry["num_bytes"] / max(entry["input_bytes"], 1)
        code = entry.get("code_version", {})
        lines += [
            "",
            f"split={split}: {entry['num_scenarios']} scenarios in {len(files)} shards, "
            f"{_mib(entry['num_bytes'])} ({ratio:.2f}x of {_mib(entry['input_bytes'])} TFRecord input), "
            f"{entry['num_rejected']} rejected"
            + (f" (see {entry['rejects_report']})" if entry["num_rejected"] else ""),
            f"  inputs: {len(entry['inputs'])} files, {sum(x['records'] for x in entry['inputs'])} records; "
            f"jobs: {entry['num_jobs']}; code {code.get('package')} git {str(code.get('git_commit'))[:10]}"
            + (" (dirty)" if code.get("git_dirty") else ""),
            f"  segments: {entry['config']['segments']}",
        ]
        if "dataset" in entry:  # stores made before the dataset record lack it
            lines.append("  " + dataset_line(entry["dataset"]))
        if not files:
            continue
        # Every read goes through read_shard: a missing or damaged shard (page checksums) is one line.
        valid_points = np.concatenate([_roadgraph_counts(Path(f), split)[2] for f in files])
        columns = ["num_valid_current", "num_vehicles", "num_pedestrians", "num_cyclists", "sdc_speed_current",
                   "sdc_route_length", "route_seg_index", "edge_seg_index"]  # fmt: skip
        frame = pl.from_arrow(pa.concat_tables([read_shard(Path(f), split, columns) for f in files])).select(
            *columns[:6], pl.col("route_seg_index").list.len().alias("route_segments"),
            pl.col("edge_seg_index").list.len().alias("edge_segments"),
        )  # fmt: skip
        frame = frame.with_columns(pl.Series("roadgraph_points_valid", valid_points))
        lines.append("  per scenario (mean / min / median / max):")
        for col in frame.columns:
            v = frame[col].cast(pl.Float64)
            lines.append(f"    {col:<22} {v.mean():>10.2f} {v.min():>10.2f} {v.median():>10.2f} {v.max():>10.2f}")
        totals = {name: 0 for name in _TYPE_NAMES.values()}
        for path in files:
            t = read_shard(path, split, ["object_type", "traj_valid", "num_steps"])
            types, _ = padded_list(t.column("object_type"), fill=-1)  # (n, A)
            n, a = types.shape
            steps = int(t.column("num_steps")[0].as_py()) if n else 0
            valid, _ = decode_blob_column(t.column("traj_valid"), np.bool_, a * steps, False)
            present = valid.reshape(n, a, steps).any(axis=-1)  # (n, A)
            for code, name in _TYPE_NAMES.items():
                totals[name] += int(((types == code) & present).sum())
        lines.append("  objects valid at any step: " + ", ".join(f"{k} {v}" for k, v in totals.items()))
    return "\n".join(lines)


def dataset_line(dataset: dict) -> str:
    """`ecd inspect`'s line on what a split was made from (pipeline.store.ingest_jobs.dataset_info)."""
    formats = ", ".join(f"{n} {kind}" for kind, n in dataset["formats"].items()) or "no records"
    points = dataset["roadgraph_points"]
    if dataset["capacity"]:
        version = f" (WOMD {dataset['womd_version']})" if dataset["womd_version"] else ""
        capacity = f"{dataset['capacity']} roadgraph points per scenario{version}"
    else:
        capacity = f"roadgraph points vary per scenario ({points['min']}-{points['max']}); no one capacity"
    return f"records: {formats}; {capacity}"
