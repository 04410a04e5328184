"""The Ego-Shifting sweep figure (paper Fig. 6): each metric against shift magnitude, one line per
planner, for xy-only and yaw-only shifts, with 95 % confidence bands. PNG and SVG."""

from __future__ import annotations

from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pipeline.util.atomic import atomic_path
from sim.protocol import metrics

TITLES = {"AR": "arrival rate", "AR[95:75]": "arrival rate AR[95:75]", "OR": "offroad rate",
          "CR": "collision rate", "PR": "progress"}  # fmt: skip


def _panels(rows: list[dict]) -> list[str]:
    """The protocol's metrics but AR90 (the AR[95:75] panel covers it)."""
    protocol = rows[0].get("protocol", "end-at-arrival") if rows else "full-episode"
    return [m.name for m in metrics(protocol) if m.name != "AR90"]


def _series(rows: list[dict], planner: tuple[str, str], agents: str, axis: str):
    """(x, value, low, high) of the xy-only (axis="xy") or yaw-only (axis="yaw") settings."""
    pts = []
    for r in rows:
        if (r["planner"], r["dynamics"]) != planner or r["agents"] != agents:
            continue
        if axis == "xy" and r["max_yaw_deg"] == 0:
            pts.append((r["max_xy"], r))
        elif axis == "yaw" and r["max_xy"] == 0:
            pts.append((r["max_yaw_deg"], r))
    pts.sort(key=lambda p: p[0])
    return pts


def plot_sweep(rows: list[dict], stem: Path) -> list[Path]:
    """Write stem.png and stem.svg; one figure row per (agents, axis)."""
    planners = list(dict.fromkeys((r["planner"], r["dynamics"]) for r in rows))
    agent_sets = list(dict.fromkeys(r["agents"] for r in rows))
    panels = [(a, axis) for a in agent_sets for axis in ("xy", "yaw")]
    fig = Figure(figsize=(13, 2.9 * len(panels)), constrained_layout=True)
    FigureCanvasAgg(fig)
    names = _panels(rows)
    axes = fig.subplots(len(panels), len(names), squeeze=False)
    colours = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf"]
    for i, (agents, axis) in enumerate(panels):
        for j, m in enumerate(names):
            ax = axes[i][j]
            for k, planner in enumerate(planners):
                pts = _series(rows, planner, agents, axis)
                if not pts:
                    continue
                x = [p[0] for p in pts]
                colour = colours[k % len(colours)]
                ax.plot(
                    x, [p[1][m] for p in pts], marker="o", ms=3.5, color=colour, label=f"{planner[0]} ({planner[1]})"
                )
                ax.fill_between(
                    x, [p[1][f"{m}_low"] for p in pts], [p[1][f"{m}_high"] for p in pts], color=colour, alpha=0.15, lw=0
                )
            ax.set_xlabel("max xy shift [m]" if axis == "xy" else "max yaw shift [deg]", fontsize=8)
            ax.set_ylabel(f"{m} [%]", fontsize=8)
            ax.set_title(f"{TITLES[m]} — {axis}-only shifts, {agents} agents", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=len(handles), fontsize=8, frameon=False)
    paths = []
    for fmt in ("png", "svg"):
        path = Path(f"{stem}.{fmt}")
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=fmt, dpi=110)
        paths.append(path)
    return paths
