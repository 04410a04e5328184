"""AR and OR against the fraction of training data, from `ecd eval` runs of IL checkpoints.

    .venv/bin/python scripts/plot_fractions.py runs/bench 1600 docs/img/il_fraction.png

Two series of scripts/il_synthetic.sh, each at equal optimiser steps across fractions:
RUNS/eval-frac-K (2,500-3,000 steps) and RUNS/eval-frac-long-K (10,000 steps; the full data set's
point is the main run, RUNS/eval-il-waypoints-log). K = scenarios in the subset, x = K / TOTAL;
shaded: 95 % intervals. Prints the points as a markdown table. The runs' protocol decides the
metrics (full-episode: AR[95:75], AR90, OR, CR, PR; end-at-arrival runs, RUNS/...-arrival: AR, OR,
CR, PR); pass `arrival` as a fourth argument to plot those. Reads each run's summary.json (the
values) and summary.csv (whose columns M, M_low, M_high give the metrics in the protocol's order).
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def _summary(run: Path) -> dict:
    return json.loads((run / "summary.json").read_text())["runs"][0]


def _metric_names(run: Path) -> list[str]:
    """The run's metrics in the order `ecd eval` writes them: the summary.csv columns M with M_low and M_high."""
    with (run / "summary.csv").open(newline="") as f:
        header = next(csv.reader(f))
    return [c for c in header if f"{c}_low" in header and f"{c}_high" in header]


def _series(runs: Path, prefix: str, total: int, full: Path | None, tail: str) -> list[tuple[int, Path]]:
    """(K, run directory) of RUNS/PREFIX-K[TAIL], K all digits ("eval-frac-*" also matches "eval-frac-long-K"),
    with `full` as the point K = TOTAL where there is none, sorted by K."""
    suffix = {d: d.name[len(prefix) + 1 : len(d.name) - len(tail)] for d in runs.glob(f"{prefix}-*{tail}")}
    points = {int(k): d for d, k in suffix.items() if k.isdigit()}
    if full is not None and full.is_dir() and total not in points:
        points[total] = full
    return sorted(points.items())


def main(runs: Path, total: int, out: Path, tail: str = "") -> None:
    folders = {
        "2,500-3,000 optimiser steps": _series(runs, "eval-frac", total, None, tail),
        "10,000 optimiser steps": _series(runs, "eval-frac-long", total, runs / f"eval-il-waypoints-log{tail}", tail),
    }
    names = _metric_names(next(d for points in folders.values() for _, d in points))
    series = {label: [(k, _summary(d)) for k, d in points] for label, points in folders.items()}
    arrival = names[0]
    fig = Figure(figsize=(10, 3.6), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    for (label, points), style in zip(series.items(), ("--", "-"), strict=True):
        if not points:
            continue
        x = [100 * k / total for k, _ in points]
        for ax, m, c in ((axes[0], arrival, "#2ca02c"), (axes[1], "OR", "#d62728")):
            ax.plot(x, [r[m] for _, r in points], style, marker="o", color=c, label=label)
            lo, hi = [r[f"{m}_low"] for _, r in points], [r[f"{m}_high"] for _, r in points]
            ax.fill_between(x, lo, hi, color=c, alpha=0.12)
    ticks = sorted({k for points in series.values() for k, _ in points})
    for ax, m in zip(axes, (arrival, "OR"), strict=True):
        ax.set_xscale("log")
        ax.set_xticks([100 * k / total for k in ticks], [f"{100 * k / total:g} %" for k in ticks])
        ax.minorticks_off()
        ax.set_xlabel(f"fraction of the {total} training scenarios")
        ax.set_ylabel(f"{m}, closed loop, log replay [%]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("IL-waypoints (tiny) against training data", fontsize=10)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print("| budget | scenarios | fraction | " + " | ".join(f"{m} [%]" for m in names) + " |")
    print("|---|---|---|" + "---|" * len(names))
    for label, points in series.items():
        for k, r in points:
            cells = [f"{r[m]:.1f} [{r[f'{m}_low']:.1f}, {r[f'{m}_high']:.1f}]" for m in names]
            print(f"| {label} | {k} | {100 * k / total:g} % | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3]), "-arrival" if sys.argv[4:] == ["arrival"] else "")
