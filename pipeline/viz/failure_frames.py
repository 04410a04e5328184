"""Frames of failed episodes with the observation tokens the planner saw (`ecd report --mode failures`).

An episode is simulated again as `ecd render episodes` does (pipeline/episodes/resimulate.py:
checked to reproduce the run's flags), its planner wrapped (`observing`) in an `ObservingPlanner`,
which acts as the planner does and keeps, at the chosen steps, what `model.tokens.observe` gives with the checkpoint's
token layout (model/checkpoint.py `load_model`, the layout a LearnedPlanner carries): the tokens the
model acted on. One PNG per episode, two panels: the scene LEAD steps (0.5 s) before the step that
led to the failure and at that step (t = failure step − 1), each with the observed tokens drawn over
it — route rectangles (teal), road-edge rectangles (magenta), agent boxes (green), the field of view
(dashed) — and on the second the SDC's box at the failure step outlined in violet. Tokens are
`[type, x, y, w, h, yaw, attr]` in the SDC frame (x forward, y left; w the width, h the length),
turned back into the world with the SDC pose at the step they were observed. A low-progress episode
has no failure step: its frames are those before the end of the episode.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from PIL import Image

from model.tokens import TOKEN_TYPES, TokenLayout, observe
from pipeline.util.atomic import atomic_path
from pipeline.viz.rollout_frames import FLAG_COLOR, _on_cpu, simulated_scenario
from pipeline.viz.scene_picture import SDC_PATH_LABEL, _draw, _sorted, png_name
from sim.env import SimState, Simulator
from sim.overlap import box_corners
from sim.planners import Planner
from sim.scenario import CURRENT_STEP

LEAD = 5  # steps (0.5 s) between the two panels
TOKEN_STYLE = {  # token type -> (edge colour, face colour, legend label, zorder: route and road under the boxes)
    "route": ("#008c8c", (0.0, 0.55, 0.55, 0.22), "route tokens", 4.8),
    "road": ("#e6007e", (0.90, 0.0, 0.49, 0.45), "road-edge tokens", 4.8),
    "agent": ("#2ca02c", (0.17, 0.63, 0.17, 0.12), "agent tokens", 5.7),
}
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


class ObservingPlanner:
    """Acts as `inner` and keeps, at `steps[b]` (step numbers t, (B, K) int64) of each scenario b, the tokens
    `observe(sim, state, layout)` gives it and the SDC pose they are relative to: `seen[(b, t)] =
    (values (N, 7), mask (N,), pose (3,) world x, y, yaw)`, on the CPU."""

    def __init__(self, inner: Planner, layout: TokenLayout, steps: torch.Tensor) -> None:
        self.inner, self.layout, self.steps = inner, layout, steps
        self.name, self.dynamics = inner.name, inner.dynamics
        self.seen: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    def act(self, sim: Simulator, state: SimState) -> torch.Tensor:
        hits = (self.steps.to(state.t.device) == state.t[:, None]).any(dim=1)
        rows = hits.nonzero().flatten()
        if rows.numel():  # a few scenarios at a few steps
            with torch.no_grad():
                tok = observe(sim, state, self.layout, rows)
            sdc = sim.sdc.index_select(0, rows)
            pose = torch.cat([state.xyz[rows, sdc, :2], state.yaw[rows, sdc, None]], dim=-1).cpu()
            for i, (b, t) in enumerate(zip(rows.tolist(), state.t[rows].tolist(), strict=True)):
                self.seen.setdefault((b, t), (tok.values[i].cpu(), tok.mask[i].cpu(), pose[i]))
        return self.inner.act(sim, state)


def panel_steps(episode: dict) -> tuple[int, int, int]:
    """(first panel's t, second panel's t, the failure's t) of an episode row (`failure_step`, `steps`): the
    failure step, or for a low-progress episode its last state."""
    end = int(episode["failure_step"]) if int(episode["failure_step"]) >= 0 else CURRENT_STEP + int(episode["steps"])
    return max(CURRENT_STEP, end - 1 - LEAD), end - 1, end


def token_corners(values: torch.Tensor, mask: torch.Tensor, pose: torch.Tensor) -> dict[str, np.ndarray]:
    """World-frame corners (n, 4, 2) of the real route, road and agent tokens of one observation."""
    x, y, w, h, yaw = (values[:, i].double() for i in range(1, 6))
    ex, ey, eyaw = pose.double()
    c, s = torch.cos(eyaw), torch.sin(eyaw)
    wx, wy = ex + c * x - s * y, ey + s * x + c * y
    corners = box_corners(wx, wy, yaw + eyaw, h, w).numpy()
    kinds = values[:, 0].round().long()
    return {k: corners[(mask & (kinds == TOKEN_TYPES[k])).numpy()] for k in TOKEN_STYLE}


def draw_tokens(ax, values: torch.Tensor, mask: torch.Tensor, pose: torch.Tensor, layout: TokenLayout, entries):
    """The observation's tokens and the field of view over a drawn scene; adds their legend entries."""
    for k, polys in token_corners(values, mask, pose).items():
        edge, face, label, z = TOKEN_STYLE[k]
        if len(polys):
            ax.add_collection(PolyCollection(polys, facecolors=[face], edgecolors=edge, linewidths=0.9, zorder=z))
            entries[f"{label} ({len(polys)})"] = (90 + list(TOKEN_STYLE).index(k), Patch(fc=face, ec=edge))
    ex, ey, eyaw = pose.double()[:, None]
    size = torch.tensor([2 * layout.fov_x, 2 * layout.fov_y], dtype=torch.float64)[:, None]
    c = box_corners(ex, ey, eyaw, size[0], size[1]).numpy()[0]
    ax.fill(c[:, 0], c[:, 1], facecolor="none", edgecolor="#555555", ls="--", lw=1.0, zorder=5.4)
    entries["field of view"] = (95, Patch(fc="none", ec="#555555", ls="--"))


def _panel(fig, rect, sc, sim_sc, result, b: int, t: int, seen, layout, title: str, failure_t: int | None):
    """One panel: the simulated scene at t, the tokens observed there, the SDC at failure_t outlined."""
    ax = fig.add_axes(rect)
    entries = _draw(ax, sim_sc, 0, t, 45.0, title)
    if SDC_PATH_LABEL in entries:  # in a rollout, the SDC's path drawn by the renderer is the simulated one
        entries["SDC simulated path"] = entries.pop(SDC_PATH_LABEL)
    values, mask, pose = seen[(b, t)]
    draw_tokens(ax, values, mask, pose, layout, entries)
    if failure_t is not None:
        tr = result.trace
        k = failure_t - int(tr.t[b, 0])
        sdc = int(sc.objects.sdc_index[b])
        if 0 <= k < tr.t.shape[1]:
            box = box_corners(tr.xyz[b, sdc, k, 0], tr.xyz[b, sdc, k, 1], tr.yaw[b, sdc, k], sc.log.dims[b, sdc, 0],
                              sc.log.dims[b, sdc, 1]).numpy()  # fmt: skip
            ax.fill(box[:, 0], box[:, 1], facecolor="none", edgecolor=FLAG_COLOR, lw=2.5, zorder=6)
            entries[f"SDC at t={failure_t}"] = (96, Patch(fc="none", ec=FLAG_COLOR, lw=2.5))
    return ax, entries


def failure_frame(sc, result, b: int, episode: dict, seen, layout: TokenLayout, out: Path, dpi: int = 80) -> Path:
    """Write the two-panel PNG of episode row `episode` (scenario b of the batch) to `out`."""
    first, second, end = panel_steps(episode)
    sim_sc = simulated_scenario(sc, result, b)
    fig = Figure(figsize=(12.0, 5.6), dpi=dpi)
    FigureCanvasAgg(fig)
    kind = episode["failure"]
    what = f"{kind} at t={end}" if int(episode["failure_step"]) >= 0 else f"{kind} (episode ends at t={end})"
    head = f"{episode['label']}: {what}"
    _panel(fig, (0.05, 0.08, 0.36, 0.8), sc, sim_sc, result, b, first, seen, layout, f"{head}\n{LEAD} steps before",
           None)  # fmt: skip
    ax, entries = _panel(fig, (0.45, 0.08, 0.36, 0.8), sc, sim_sc, result, b, second, seen, layout,
                         f"{episode['scenario_id']}\nthe last step before it", end)  # fmt: skip
    handles, labels = _sorted(entries)
    ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        Image.fromarray(img).save(tmp, format="PNG", optimize=True)
    return out


def frame_name(episode: dict) -> str:
    """The PNG file name of an episode's frame: scenario, planner, setting, intention and kind."""
    parts = (episode["scenario_id"], episode["label"], episode["setting"], episode["intention"], episode["failure"])
    return "__".join(png_name(p) if i == 0 else _UNSAFE.sub("_", str(p)) for i, p in enumerate(parts)) + ".png"


def observing(planner: Planner, members: list[dict]) -> ObservingPlanner:
    """`planner` watched at the panel steps of the episode rows `members` (its batch, in batch order), with
    its checkpoint's token layout (a reference planner has none: the default layout)."""
    steps = torch.tensor([panel_steps(m)[:2] for m in members], dtype=torch.int64)
    return ObservingPlanner(planner, getattr(planner, "layout", None) or TokenLayout(), steps)


def draw_failure_frames(groups: Iterable, out_dir: Path) -> list[tuple[dict, Path]]:
    """One frame per episode of simulated groups (pipeline/episodes/resimulate.py `resimulate` with
    wrap=`observing`, of rows with `label`, `failure`, `failure_step`, `intention`: pipeline/episodes/
    failures.py `frame_picks`), into out_dir; returns (episode row, path) pairs in simulated order."""
    written = []
    for group in groups:
        sc, result, watched = group.scenario.to("cpu"), _on_cpu(group.result), group.planner
        for b, m in enumerate(group.members):
            path = failure_frame(sc, result, b, m, watched.seen, watched.layout, Path(out_dir) / frame_name(m))
            written.append((m, path))
    return written
