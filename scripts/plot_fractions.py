"""AR (and OR, CR) against the fraction of training data, from `ecd eval` runs of IL checkpoints.

    .venv/bin/python scripts/plot_fractions.py runs/bench 1600 docs/img/il_fraction.png

reads RUNS/eval-frac-K/summary.json for every K (scenarios in the subset) and plots each metric
with its 95 % interval against K / TOTAL.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def main(runs: Path, total: int, out: Path) -> None:
    points = []
    for d in sorted(runs.glob("eval-frac-*"), key=lambda p: int(p.name.rsplit("-", 1)[1])):
        row = json.loads((d / "summary.json").read_text())["runs"][0]
        points.append((int(d.name.rsplit("-", 1)[1]) / total, row))
    fig = Figure(figsize=(6.4, 3.6), constrained_layout=True)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for m, c in (("AR", "#2ca02c"), ("OR", "#d62728"), ("CR", "#9467bd")):
        x = [100 * f for f, _ in points]
        ax.plot(x, [r[m] for _, r in points], marker="o", color=c, label=m)
        ax.fill_between(x, [r[f"{m}_low"] for _, r in points], [r[f"{m}_high"] for _, r in points], color=c, alpha=0.15)
    ax.set_xscale("log")
    ax.set_xticks([100 * f for f, _ in points], [f"{100 * f:g} %" for f, _ in points])
    ax.set_xlabel(f"fraction of the {total} training scenarios")
    ax.set_ylabel("closed loop, log replay [%]")
    ax.set_title("IL-waypoints (tiny) against training data, equal optimiser steps", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    for f, r in points:
        ar = f"AR {r['AR']:.2f} [{r['AR_low']:.2f}, {r['AR_high']:.2f}]"
        print(f"{100 * f:6.1f} %  {ar}  OR {r['OR']:.2f}  CR {r['CR']:.2f}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3]))
