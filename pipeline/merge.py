"""`ecd merge eval|embed`: the N parts of a sharded `ecd eval` / `ecd embed` (pipeline/store/sharding.py)
joined into what one process writes.

First the parts are checked to be the complete set 0..N-1 of one run (shards.order_parts: each
finished, the same shard count, run fingerprint — configuration, scenario ids, store manifest —
code version, batch and device); the first missing or mismatching part is named in one line.

eval  OUT/runs/KEY/episodes.parquet: the parts' runs/KEY/episodes.parquet concatenated in shard
      order (the single run's rows, order and schema); summary.json recomputed from them; then
      OUT/episodes.parquet, summary.{md,csv,json}, summary_intention.csv, sweep.{png,svg} and
      timing.json as `ecd eval` writes them (pipeline/episodes/tables.py write_evaluation), and config.json the single
      run's (its fingerprint: `ecd eval` with the same arguments into OUT resumes, every run done).
      Differs from one process: the seconds and episodes_per_s of runs/KEY/summary.json and the
      seconds of timing.json (summed over the parts' times), and sweep.svg, which differs between
      any two runs (matplotlib writes the date and random ids into it; sweep.png is the same).
embed EMB/part-NNNNN.parquet copied (the shards already wrote them under the single run's names),
      plan.json and manifest.json the single run's: nothing differs.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.episodes.tables import evaluation_report, summarize, summary_row, write_evaluation
from pipeline.store.sharding import Part, Shard, order_parts
from pipeline.util.atomic import atomic_path, write_json_atomic
from pipeline.util.input_error import InputError
from pipeline.util.outdir import claim_output_dir
from pipeline.util.provenance import fingerprint
from sim.choices import Protocol

# What may differ between the parts of one run (all else of config.json / manifest.json must agree).
EVAL_PART_KEYS = frozenset({"fingerprint", "scenarios", "shard"})
EMBED_PART_KEYS = frozenset({"fingerprint", "scenarios", "shard", "shards", "rows"})


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        raise InputError(f"{path}: unreadable (not JSON)") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: not a JSON object")
    return data


def _part(path: Path, marker: str, done: str, stage: str) -> Part:
    """A shard's folder: its `marker` (config.json or manifest.json) with a shard record, finished (`done` there)."""
    if not (path / marker).is_file():
        raise InputError(f"{path}: not an `ecd {stage}` output (no {marker})")
    config = _read_json(path / marker)
    shard = config.get("shard")
    if not isinstance(shard, dict):
        raise InputError(f"{path}: not one shard of several ({marker} records none; see `ecd {stage} --num-shards`)")
    if not (path / done).is_file():
        raise InputError(f"{path}: {Shard(shard['index'], shard['count']).describe()} is unfinished (no {done}); "
                         f"re-run it")  # fmt: skip
    return Part(path, config, shard)


# --------------------------------------------------------------------------- eval


def _run_table(parts: list[Part], key: str) -> tuple[pa.Table, list[dict]]:
    """One run's episodes over all parts, in shard order (rows: the scenarios), and the parts' run summaries."""
    tables, done = [], []
    for p in parts:
        run_dir = p.path / "runs" / key
        if not (run_dir / "summary.json").is_file():
            raise InputError(f"{run_dir}: run missing or unfinished in {p.path}")
        table = pq.read_table(run_dir / "episodes.parquet")
        expected = p.shard["stop"] - p.shard["start"]
        if table.num_rows != expected:
            raise InputError(f"{run_dir}/episodes.parquet: {table.num_rows} episodes, expected {expected}")
        tables.append(table)
        done.append(_read_json(run_dir / "summary.json"))
    try:
        merged = pa.concat_tables(tables)
    except pa.ArrowInvalid as exc:
        raise InputError(f"runs/{key}: the parts' episodes tables differ ({str(exc).splitlines()[0]})") from None
    return merged.combine_chunks(), done  # one chunk per column, as the single run's table


def merge_eval(parts: Sequence[Path], out: Path) -> list[dict]:
    """Join the shard folders of one sharded `ecd eval` into out; returns the summary rows."""
    ordered = order_parts([_part(Path(p), "config.json", "timing.json", "eval") for p in parts], EVAL_PART_KEYS,
                          "evaluation")  # fmt: skip
    first = ordered[0]
    config = {k: v for k, v in first.config.items() if k != "shard"}
    config |= {"fingerprint": first.shard["run_fingerprint"], "scenarios": first.shard["scenarios_total"]}
    protocol = Protocol.parse(config["protocol"])
    out = Path(out)
    claim_output_dir(out, "config.json", config["fingerprint"], "an evaluation")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "config.json", config)
    rows, tables, timings = [], [], []
    for key in first.shard["runs"]:  # the single run's order: planner-major, then setting
        table, done = _run_table(ordered, key)
        row = summary_row(done[0], summarize(table, protocol))
        seconds = round(math.fsum(d.get("seconds", math.nan) for d in done), 3)
        run_dir = out / "runs" / key
        with atomic_path(run_dir / "episodes.parquet") as tmp:
            pq.write_table(table, tmp)
        rate = round(table.num_rows / seconds, 2) if seconds else math.nan
        write_json_atomic(run_dir / "summary.json", {**row, "seconds": seconds, "episodes_per_s": rate})
        rows.append(row)
        tables.append(table)
        timings.append(seconds)
    write_evaluation(out, rows, tables, protocol, bool(config["sweep"]), timings)
    return rows


# --------------------------------------------------------------------------- embed


def merge_embed(parts: Sequence[Path], out: Path) -> dict:
    """Join the shard folders of one sharded `ecd embed` into out; returns the manifest."""
    ordered = order_parts([_part(Path(p), "manifest.json", "manifest.json", "embed") for p in parts],
                          EMBED_PART_KEYS, "embeddings")  # fmt: skip
    first = ordered[0]
    key = first.shard["run_fingerprint"]
    plan = {k: v for k, v in _read_json(first.path / "plan.json").items() if k not in ("shard", "fingerprint")}
    if fingerprint(plan) != key:
        raise InputError(f"{first.path}/plan.json: does not match the run fingerprint {key} (edited?)")
    names = [name for p in ordered for name in p.config["shards"]]
    if names != [f"part-{k:05d}.parquet" for k in range(len(plan["chunks"]))]:
        raise InputError(f"merge: the parts hold shards {names[0]} .. {names[-1]}, not the run's "
                         f"{len(plan['chunks'])} chunks")  # fmt: skip
    out = Path(out)
    claim_output_dir(out, "plan.json", key, "embeddings")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "plan.json", {**plan, "fingerprint": key})
    for p in ordered:
        for name in p.config["shards"]:
            if not (p.path / name).is_file():
                raise InputError(f"{p.path / name}: embedding shard missing")
            with atomic_path(out / name) as tmp:
                shutil.copyfile(p.path / name, tmp)
    manifest = {k: v for k, v in first.config.items() if k != "shard"} | {
        "fingerprint": key, "scenarios": first.shard["scenarios_total"], "shards": names,
        "rows": [n for p in ordered for n in p.config["rows"]],
    }  # fmt: skip
    write_json_atomic(out / "manifest.json", manifest)  # last, as `ecd embed` writes it
    return manifest


def report_eval(rows: list[dict], parts: Sequence[Path], out: Path) -> str:
    return evaluation_report(rows, out) + f"\nmerged {len(parts)} shard folders"


def report_embed(manifest: dict, parts: Sequence[Path], out: Path) -> str:
    return (f"wrote {out}: {manifest['scenarios']} latents of {manifest['dims']} dims (split {manifest['split']!r}, "
            f"{len(manifest['shards'])} shards) merged from {len(parts)} shard folders")  # fmt: skip
