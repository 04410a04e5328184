"""Training curves, RUN/curves.png, redrawn from a run's CSV logs at every checkpoint:
`plot_il_curves` (IL: weighted L1 loss and closed-loop validation AR/OR/CR against training samples,
from losses.csv and validation.csv) and `plot_ppo_curves` (PPO: episode return, training and
validation arrival against env-steps, from iterations.csv and validation.csv). Written atomically,
with matplotlib's Agg canvas (no display).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.util.atomic import atomic_path
from pipeline.util.trainer_shared import arrival_key, read_rows


def plot_il_curves(run: Path) -> None:
    """RUN/curves.png of an IL run: the training loss (per step and a moving mean) and closed-loop
    validation AR, OR and CR against training samples."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    losses, val = read_rows(run / "losses.csv"), read_rows(run / "validation.csv")
    fig = Figure(figsize=(10, 3.4), constrained_layout=True)
    FigureCanvasAgg(fig)
    a, b = fig.subplots(1, 2)
    if losses:
        x, y = np.array([int(r["samples"]) for r in losses]), np.array([float(r["loss"]) for r in losses])
        a.plot(x, y, lw=0.5, color="#1f77b4", alpha=0.35, label="per step")
        k = max(1, min(len(y) // 20, 200))  # moving mean over k steps
        if k > 1:
            a.plot(x[k - 1 :], np.convolve(y, np.ones(k) / k, mode="valid"), lw=1.5, color="#1f77b4",
                   label=f"mean of {k} steps")  # fmt: skip
        a.legend(fontsize=8)
    a.set_xlabel("training samples")
    a.set_ylabel("weighted L1 loss")
    a.set_yscale("log")
    a.grid(alpha=0.3)
    if val:
        x = [int(r["samples"]) for r in val]
        arrival = arrival_key(val[0])
        for m, c in ((arrival, "#2ca02c"), ("OR", "#d62728"), ("CR", "#9467bd")):
            b.plot(x, [float(r[m]) for r in val], marker="o", ms=3, color=c, label=m)
        b.legend(fontsize=8)
    b.set_xlabel("training samples")
    b.set_ylabel("closed-loop validation [%]")
    b.grid(alpha=0.3)
    with atomic_path(run / "curves.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)


def plot_ppo_curves(run: Path) -> None:
    """RUN/curves.png of a PPO run: training return, and training and validation arrival, against env-steps."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows, val = read_rows(run / "iterations.csv"), read_rows(run / "validation.csv")
    fig = Figure(figsize=(10, 3.4), constrained_layout=True)
    FigureCanvasAgg(fig)
    a, b = fig.subplots(1, 2)
    done = [r for r in rows if r["return"] != ""]
    if done:
        a.plot([int(r["env_steps"]) for r in done], [float(r["return"]) for r in done], lw=1, color="#1f77b4")
    a.set_xlabel("env-steps")
    a.set_ylabel("episode return (training)")
    a.grid(alpha=0.3)
    if done:
        key = arrival_key(done[0])
        b.plot([int(r["env_steps"]) for r in done], [float(r[key]) for r in done], lw=1, color="#9ecae1",
               label=f"training {key}")  # fmt: skip
    if val:
        key = arrival_key(val[0])
        b.plot([int(r["env_steps"]) for r in val], [float(r[key]) for r in val], marker="o", ms=3, color="#2ca02c",
               label=f"validation {key}")  # fmt: skip
    b.set_xlabel("env-steps")
    b.set_ylabel("arrival [%]")
    b.legend(fontsize=8)
    b.grid(alpha=0.3)
    with atomic_path(run / "curves.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
