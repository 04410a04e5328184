"""PPO learning curves of several runs: validation AR and training return against env-steps.

    .venv/bin/python scripts/plot_ppo.py runs/ppo/ppo-s0 runs/ppo/ppo-s1 [...] --out docs/img/ppo_curves.png

Left: closed-loop validation (RUN/validation.csv, the evaluator on the run's validation
scenarios; iteration 0 is the IL checkpoint PPO starts from). Middle: mean return of the training
episodes finished in each iteration (smoothed over 10 iterations). Right: their offroad and
collision rates. Prints the last validation row of every run.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def _rows(path: Path) -> list[dict]:
    return list(csv.DictReader(path.open())) if path.is_file() else []


def _smooth(y: np.ndarray, k: int = 10) -> np.ndarray:
    if len(y) < k:
        return y
    return np.convolve(y, np.ones(k) / k, mode="valid")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    fig = Figure(figsize=(13, 3.6), constrained_layout=True)
    FigureCanvasAgg(fig)
    a, b, c = fig.subplots(1, 3)
    colors = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]
    for run, color in zip(args.runs, colors * 4, strict=False):
        val = _rows(run / "validation.csv")
        it = [r for r in _rows(run / "iterations.csv") if r["return"] != ""]
        if val:
            key = "AR[95:75]" if "AR[95:75]" in val[0] else "AR"
            x = [int(r["env_steps"]) / 1e6 for r in val]
            a.plot(x, [float(r[key]) for r in val], marker="o", ms=3, color=color, label=run.name)
            a.plot(x, [float(r["OR"]) for r in val], ls=":", color=color, lw=1)
            print(f"{run}: {dict(list(val[-1].items())[:8])}")
        if it:
            x = np.array([int(r["env_steps"]) for r in it]) / 1e6
            k = min(10, len(it))
            b.plot(x[k - 1 :], _smooth(np.array([float(r["return"]) for r in it]), k), color=color, label=run.name)
            c.plot(x[k - 1 :], _smooth(np.array([float(r["OR"]) for r in it]), k), color=color, label=f"{run.name} OR")
            c.plot(x[k - 1 :], _smooth(np.array([float(r["CR"]) for r in it]), k), color=color, ls="--",
                   label=f"{run.name} CR")  # fmt: skip
    a.set_ylabel("validation AR[95:75] (solid), OR (dotted) [%]")
    b.set_ylabel("training episode return (mean of 10 iterations)")
    c.set_ylabel("training episodes: OR (solid), CR (dashed) [%]")
    for ax in (a, b, c):
        ax.set_xlabel("env-steps [M]")
        ax.grid(alpha=0.3)
    a.legend(fontsize=8)
    b.legend(fontsize=8)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)


if __name__ == "__main__":
    main()
