"""Rendered closed-loop rollouts: an animated GIF or a PNG strip of simulated steps.

The simulated poses of a `sim.closed_loop.Trace` replace the logged ones from the first controlled
step on, so the scenario renderer (pipeline/viz/scene_picture.py) draws the simulated world: roadgraph by
type, every object's box, trails. On top: the SDC's *logged* path (grey dashes, the route), the
SDC box outlined in red at steps flagged overlap or offroad, and a line of metric flags.
GIFs are written with Pillow (already installed with matplotlib), frames in memory, atomically.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from PIL import Image

from pipeline.util.atomic import atomic_path
from pipeline.util.input_error import InputError
from pipeline.viz.scene_picture import SDC_PATH_LABEL, _draw, _sorted
from sim.closed_loop import Rollout
from sim.overlap import box_corners
from sim.scenario import Scenario

FLAG_COLOR = "#9400d3"  # violet: distinct from the SDC red
ROUTE_COLOR = "#555555"


def simulated_scenario(sc: Scenario, rollout: Rollout, b: int) -> Scenario:
    """Scenario b (batch of one) whose log holds the simulated poses from the first controlled step."""
    tr = rollout.trace
    if tr is None:
        raise ValueError("rollout was not recorded (rollout(..., record=True))")
    steps = tr.t[b].tolist()  # (S+1,) simulated step of each recorded state
    log = sc.log
    xyz, yaw, valid = log.xyz[b : b + 1].clone(), log.yaw[b : b + 1].clone(), log.valid[b : b + 1].clone()
    first = steps[0]
    xyz[:, :, first:], yaw[:, :, first:], valid[:, :, first:] = 0.0, 0.0, False
    for k, t in enumerate(steps):  # a frozen (finished) episode repeats its last step: fine to overwrite
        xyz[0, :, t], yaw[0, :, t], valid[0, :, t] = tr.xyz[b, :, k], tr.yaw[b, :, k], tr.valid[b, :, k]
    one = lambda t: t[b : b + 1]  # noqa: E731
    new_log = replace(log, xyz=xyz, yaw=yaw, valid=valid, vel=one(log.vel), dims=one(log.dims))

    def pick(tree):
        return replace(tree, **{k: one(v) for k, v in vars(tree).items() if isinstance(v, torch.Tensor)})

    return replace(
        sc, scenario_id=(sc.scenario_id[b],), log=new_log, objects=pick(sc.objects), roadgraph=pick(sc.roadgraph),
        traffic_lights=pick(sc.traffic_lights), route=pick(sc.route), road_edges=pick(sc.road_edges),
    )  # fmt: skip


def _frame(sc: Scenario, sim_sc: Scenario, rollout: Rollout, b: int, k: int, view: float, title: str, dpi: int):
    """RGB image (H, W, 3) of recorded state k."""
    tr = rollout.trace
    t = int(tr.t[b, k])
    fig = Figure(figsize=(7.2, 5.4), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.08, 0.08, 0.62, 0.84))
    entries = _draw(ax, sim_sc, 0, t, view, title)
    sdc = int(sc.objects.sdc_index[b])
    log_xy = sc.log.xyz[b, sdc, :, :2][sc.log.valid[b, sdc]].numpy()
    ax.plot(log_xy[:, 0], log_xy[:, 1], color=ROUTE_COLOR, lw=2.0, ls=(0, (1, 1.5)), zorder=4.4)
    if SDC_PATH_LABEL in entries:  # in a rollout, the SDC's path drawn by the renderer is the simulated one
        entries["SDC simulated path"] = entries.pop(SDC_PATH_LABEL)
    order = min(o for o, _ in entries.values()) if entries else 0
    entries["SDC logged route"] = (order - 1, Line2D([], [], color=ROUTE_COLOR, lw=2.0, ls=(0, (1, 1.5))))
    steps = rollout.steps
    flags = []
    if k > 0:
        s = k - 1  # StepOutput index of the step that produced state k
        overlap, offroad = bool(steps["overlap"][b, s]), bool(steps["offroad"][b, s])
        if overlap:
            flags.append("OVERLAP")
        if offroad:
            flags.append("OFFROAD")
        if bool(steps["wrong_way"][b, s]):
            flags.append("wrong-way")
        if overlap or offroad:
            x, y, yaw = tr.xyz[b, sdc, k, 0], tr.xyz[b, sdc, k, 1], tr.yaw[b, sdc, k]
            length, width = sc.log.dims[b, sdc, 0], sc.log.dims[b, sdc, 1]
            c = box_corners(x, y, yaw, length, width).numpy()
            ax.fill(c[:, 0], c[:, 1], facecolor="none", edgecolor=FLAG_COLOR, lw=2.5, zorder=6)
        progress = float(steps["progress"][b, s])
    else:
        progress = 0.0  # the initial state: nothing done yet
    final = rollout.final
    status = "arrived" if bool(final.arrived[b]) and t >= int(final.arrival_step[b]) >= 0 else ""
    text = (
        f"progress {progress:.2f}   " + ("  ".join(flags) if flags else "no flags") + (f"   {status}" if status else "")
    )
    ax.text(0.01, 0.01, text, transform=ax.transAxes, fontsize=8, color=FLAG_COLOR if flags else "#222222",
            bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "none"}, zorder=7)  # fmt: skip
    handles, labels = _sorted(entries)
    ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    return img


def _strip_frames(rollout: Rollout, b: int, last: int) -> list[int]:
    """Four recorded states: start, just before and at the first collision/offroad, end (or thirds)."""
    final = rollout.final
    events = [int(v[b]) for v in (final.first_collision, final.first_offroad) if int(v[b]) >= 0]
    if events:
        k = min(events) - int(rollout.trace.t[b, 0])
        frames = [0, max(1, k - 10), k, last]
        if len(set(frames)) == 4:
            return frames
    return [0, last // 3, (2 * last) // 3, last]  # repeats for episodes shorter than 3 steps


def render_rollout(
    sc: Scenario, rollout: Rollout, b: int, out: Path, *, title: str, every: int = 2, view: float = 45.0, dpi: int = 80
) -> Path:
    """Write scenario b's rollout as out (.gif: animation; .png: 4 frames in a 2 x 2 grid: the
    start, 1 s before the first collision or offroad, that step, and the end); returns out."""
    out = Path(out)
    if out.suffix.lower() not in (".gif", ".png"):
        raise InputError(f"{out}: rollout output must end in .gif or .png")
    sc, rollout = sc.to("cpu"), _on_cpu(rollout)  # drawing happens on the host
    sim_sc = simulated_scenario(sc, rollout, b)
    last = int(rollout.final.steps[b])  # recorded states 0..last belong to the episode
    if out.suffix.lower() == ".gif":
        ks = list(range(0, last + 1, every))
        if ks[-1] != last:
            ks.append(last)
    else:
        ks = _strip_frames(rollout, b, last)
    frames = [_frame(sc, sim_sc, rollout, b, k, view, title, dpi) for k in ks]
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        if out.suffix.lower() == ".gif":
            images = [Image.fromarray(f).quantize(colors=128, method=Image.Quantize.MEDIANCUT) for f in frames]
            images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=100 * every, loop=0)
        else:
            grid = np.concatenate([np.concatenate(frames[:2], axis=1), np.concatenate(frames[2:], axis=1)], axis=0)
            Image.fromarray(grid).save(tmp, format="PNG", optimize=True)
    return out


def _on_cpu(result: Rollout) -> Rollout:
    """The rollout's tensors on the CPU (no copy where they are there already)."""
    trace = result.trace
    moved = {k: getattr(trace, k).cpu() for k in ("xyz", "yaw", "valid", "t")}
    return replace(result, final=result.final.to("cpu"), steps={k: v.cpu() for k, v in result.steps.items()},
                   trace=replace(trace, **moved))  # fmt: skip
