"""Summaries and tables of episodes: each metric's value and 95 % interval, per run and per
intention class, written as summary.{md,csv,json} and summary_intention.csv."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from pipeline.episodes.settings import RUN_IDENTITY
from pipeline.util.atomic import atomic_path, write_json_atomic
from pipeline.util.input_error import InputError
from pipeline.util.stats import Estimate, class_mean_interval, mean_interval, wilson
from pipeline.viz.sweep import plot_sweep
from sim.choices import Protocol
from sim.intention import INTENTIONS
from sim.protocol import Metric, metrics

ALL_EPISODES, CLASS_MEAN = "all", "class mean"  # the two averages of the per-intention table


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


def summary_row(identity: dict, est: dict[str, Estimate]) -> dict:
    """A run's summary row: its identity, the episode count, the estimates."""
    return {k: identity[k] for k in RUN_IDENTITY} | {"episodes": next(iter(est.values())).n} | estimate_fields(est)


def evaluation_report(rows: list[dict], out: Path) -> str:
    """The lines `ecd eval` prints: the summary table, the episode rate, what was written."""
    timing = json.loads((Path(out) / "timing.json").read_text())
    rate = timing["episodes"] / timing["seconds"] if timing["seconds"] else float("nan")
    sweep = ", sweep.png/svg" if (Path(out) / "sweep.png").is_file() else ""
    protocol = Protocol.parse(rows[0]["protocol"]) if rows else Protocol.FULL_EPISODE
    return (
        markdown_table(rows, protocol)
        + f"{timing['episodes']} episodes simulated in {timing['seconds']:.1f} s ({rate:.1f} episodes/s)\n"
        + f"wrote {out}/episodes.parquet, summary.md/csv/json, summary_intention.csv{sweep}"
    )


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
