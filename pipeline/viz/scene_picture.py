"""Pictures of scenarios: the roadgraph by WOMD type, object boxes at a step, the SDC's logged path.

A picture shows one scenario `b` of a batch (`sim.scenario.Scenario`) at step `t` (default the
current step, 10), in world coordinates [m] with equal aspect:
- roadgraph polylines (runs of equal `roadgraph.id` over valid points), styled per type by
  `ROADGRAPH_STYLE` (SPEC §1): lane centres light grey, road lines grey/yellow (broken = dashed,
  double = thicker), road edges black, medians orange, crosswalks and speed bumps as filled
  polygons, stop signs as red octagons;
- traffic-light stop points valid at t, coloured by state (stop / caution / go / unknown);
- objects valid at t as oriented boxes (centre `log.xyz`, yaw `log.yaw`, length and width
  `log.dims`) coloured by type, with a heading tick and a faint trail over the last second;
  the SDC in red, drawn last and thicker;
- the SDC's whole logged path (valid steps 0..90) as a red dashed line, a dot at its position at t;
- a legend of exactly the roadgraph types, signal states and object types that are drawn.

The window is +-`view` metres around the SDC at t (at its nearest valid step if it is invalid at
t), or with `view=None` a square fitted to all valid roadgraph points. Every layer is one
matplotlib collection (one per roadgraph type), built with numpy: a 20,000-point WOMD roadgraph
renders in well under a second.

Figures are `matplotlib.figure.Figure` objects printed by the Agg canvas: no pyplot, so nothing
global (backend, open-figure registry) changes and nothing needs closing; this works headless
and from threads.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from pipeline.store.loader import ScenarioStore
from pipeline.util.atomic import atomic_path
from pipeline.util.input_error import InputError
from sim.overlap import box_corners
from sim.scenario import CURRENT_STEP, DT, Scenario

TRAIL_STEPS = 10  # past steps drawn as a trail behind each object (1 s)
FIT_MARGIN = 5.0  # m added around the roadgraph when view=None
RENDER_BATCH = 8  # scenarios loaded per batch by render_store

_GREY, _WHITE_LINE, _YELLOW = "#c3c3c3", "#8a8a8a", "#e0a100"


def _line(color: str, lw: float, ls, z: float, label: str) -> dict:
    return {"kind": "line", "color": color, "linewidth": lw, "linestyle": ls, "zorder": z, "label": label}


# Per WOMD roadgraph type (SPEC §1). "kind" says how a polyline of the type is drawn: "line" (a
# LineCollection), "polygon" (a filled PolyCollection, `facecolor` inside, `color` the outline) or
# "marker" (each point a `marker` of size `markersize` [pt]).
ROADGRAPH_STYLE: dict[int, dict] = {
    0: _line(_GREY, 0.8, ":", 1.0, "lane (undefined)"),
    1: _line("#b4bccb", 0.9, "-", 1.0, "lane centre (freeway)"),
    2: _line(_GREY, 0.8, "-", 1.0, "lane centre"),
    3: _line("#5aa55a", 0.9, (0, (4, 2)), 1.1, "bike lane"),
    5: _line(_WHITE_LINE, 0.7, (0, (2, 3)), 2.0, "road line (unknown)"),
    6: _line(_WHITE_LINE, 0.9, (0, (5, 4)), 2.0, "broken white"),
    7: _line(_WHITE_LINE, 0.9, "-", 2.0, "solid white"),
    8: _line(_WHITE_LINE, 1.8, "-", 2.0, "double white"),
    9: _line(_YELLOW, 1.0, (0, (5, 4)), 2.1, "broken yellow"),
    10: _line(_YELLOW, 1.8, (0, (5, 4)), 2.1, "double broken yellow"),
    11: _line(_YELLOW, 1.0, "-", 2.1, "solid yellow"),
    12: _line(_YELLOW, 1.8, "-", 2.1, "double yellow"),
    13: _line(_YELLOW, 1.8, (0, (6, 2, 1, 2)), 2.1, "passing double yellow"),
    14: _line("#6e6e6e", 1.4, "-", 3.0, "road edge (unknown)"),
    15: _line("#111111", 1.8, "-", 3.1, "road edge"),
    16: _line("#c85a00", 1.8, "-", 3.1, "median"),
    17: {"kind": "marker", "color": "#d40000", "linewidth": 0.6, "linestyle": "-", "zorder": 6.0,
         "label": "stop sign", "marker": "8", "markersize": 9.0},
    18: {"kind": "polygon", "color": "#4f93d1", "facecolor": "#d4e8fa", "linewidth": 0.6, "linestyle": "-",
         "zorder": 0.5, "label": "crosswalk"},
    19: {"kind": "polygon", "color": "#8e44ad", "facecolor": "#e4cff0", "linewidth": 0.8, "linestyle": "-",
         "zorder": 0.6, "label": "speed bump"},
    20: {"kind": "polygon", "color": "#9a8f6a", "facecolor": "#eeeadb", "linewidth": 0.6, "linestyle": "-",
         "zorder": 0.4, "label": "driveway"},
}  # fmt: skip


def roadgraph_style(road_type: int) -> dict:
    """ROADGRAPH_STYLE[road_type], or a thin grey line labelled `type <n>` for a type outside SPEC §1."""
    return ROADGRAPH_STYLE.get(road_type) or _line("#a0a0a0", 0.8, "-", 1.0, f"type {road_type}")


# objects.object_type -> (colour, legend label); 0 (unset) is drawn as "other".
OBJECT_STYLE: dict[int, tuple[str, str]] = {
    1: ("#1f6fc5", "vehicle"),
    2: ("#f08a00", "pedestrian"),
    3: ("#2a9d3a", "cyclist"),
    4: ("#8c8c8c", "other"),
}
SDC_COLOR = "#d62728"
SDC_LABEL, SDC_PATH_LABEL = "SDC", "SDC logged path"
BOX_FACE_ALPHA = 0.45

# traffic_lights.state (SPEC §1) -> shown as; arrows and flashing lights share their colour.
_SIGNAL_GROUP = {0: "unknown", 1: "stop", 2: "caution", 3: "go", 4: "stop", 5: "caution", 6: "go", 7: "stop",
                 8: "caution"}  # fmt: skip
SIGNAL_STYLE: dict[str, tuple[str, str]] = {
    "stop": ("#e8202a", "signal stop"),
    "caution": ("#f5c400", "signal caution"),
    "go": ("#1fb53c", "signal go"),
    "unknown": ("#9a9a9a", "signal unknown"),
}

# legend order: roadgraph types by number, then signals, then objects, then the SDC
_ORDER_SIGNAL, _ORDER_OBJECT, _ORDER_SDC = 1000, 2000, 3000


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy()


def roadgraph_polylines(scenario: Scenario, b: int) -> dict[int, list[np.ndarray]]:
    """Polylines of scenario `b` by roadgraph type: {type: [(n, 2) xy arrays [m]]}, types ascending.

    A polyline is a maximal run of consecutive valid points with one `id` (and one type); a run
    is also cut where invalid points sit between valid ones, so nothing is joined across a gap.
    """
    rg = scenario.roadgraph
    valid = _np(rg.valid[b])  # (R,)
    index = np.flatnonzero(valid)
    if index.size == 0:
        return {}
    xy = _np(rg.xyz[b, :, :2])[index].astype(np.float64)  # (N, 2)
    ids, types = _np(rg.id[b])[index], _np(rg.type[b])[index]
    cut = np.flatnonzero((ids[1:] != ids[:-1]) | (types[1:] != types[:-1]) | (np.diff(index) != 1)) + 1
    pieces = np.split(xy, cut)
    first = types[np.concatenate([[0], cut])]  # type of each polyline
    order = np.argsort(first, kind="stable")
    uniq, starts = np.unique(first[order], return_index=True)
    bounds = [*starts[1:], len(order)]
    return {int(k): [pieces[i] for i in order[s:e]] for k, s, e in zip(uniq, starts, bounds, strict=True)}


def _check(scenario: Scenario, b: int, t: int, view: float | None) -> None:
    if not 0 <= b < scenario.batch_size:
        raise IndexError(f"scenario index {b} outside the batch of {scenario.batch_size}")
    steps = scenario.log.valid.shape[2]
    if not 0 <= t < steps:
        raise InputError(f"step t={t} outside 0..{steps - 1}")
    if view is not None and not view > 0:
        raise InputError(f"view must be a positive half-width in metres (got {view})")


def _draw_roadgraph(ax: Axes, polylines: dict[int, list[np.ndarray]], entries: dict) -> None:
    """One collection per roadgraph type (a LineCollection, PolyCollection or marker scatter)."""
    for road_type, lines in polylines.items():
        st = roadgraph_style(road_type)
        gid = f"roadgraph-{road_type}"
        if st["kind"] == "marker":
            pts = np.concatenate(lines)
            ax.scatter(pts[:, 0], pts[:, 1], s=st["markersize"] ** 2, marker=st["marker"], c=st["color"],
                       edgecolors="white", linewidths=st["linewidth"], zorder=st["zorder"], gid=gid)  # fmt: skip
            handle = Line2D([], [], ls="none", marker=st["marker"], markersize=st["markersize"],
                            markerfacecolor=st["color"], markeredgecolor="white")  # fmt: skip
        elif st["kind"] == "polygon":
            ax.add_collection(PolyCollection(lines, facecolors=st["facecolor"], edgecolors=st["color"],
                                             linewidths=st["linewidth"], linestyles=st["linestyle"],
                                             zorder=st["zorder"], gid=gid))  # fmt: skip
            handle = Patch(facecolor=st["facecolor"], edgecolor=st["color"], linewidth=st["linewidth"])
        else:
            ax.add_collection(LineCollection(lines, colors=st["color"], linewidths=st["linewidth"],
                                             linestyles=st["linestyle"], zorder=st["zorder"], capstyle="round",
                                             joinstyle="round", gid=gid))  # fmt: skip
            handle = Line2D([], [], color=st["color"], linewidth=st["linewidth"], linestyle=st["linestyle"])
        entries[st["label"]] = (road_type, handle)


def _draw_signals(ax: Axes, scenario: Scenario, b: int, t: int, entries: dict) -> None:
    """Traffic-light stop points valid at t, one scatter coloured by state."""
    tl = scenario.traffic_lights
    if not tl.valid.shape[2]:
        return
    on = _np(tl.valid[b, t])  # (L,)
    if not on.any():
        return
    groups = [_SIGNAL_GROUP.get(int(s), "unknown") for s in _np(tl.state[b, t])[on]]
    xy = _np(tl.xyz[b, t, :, :2])[on]
    ax.scatter(xy[:, 0], xy[:, 1], s=28, c=[SIGNAL_STYLE[g][0] for g in groups], marker="o",
               edgecolors="#222222", linewidths=0.6, zorder=4.2, gid="signals")  # fmt: skip
    for order, (group, (colour, label)) in enumerate(SIGNAL_STYLE.items()):
        if group in groups:
            handle = Line2D([], [], ls="none", marker="o", markersize=6, markerfacecolor=colour,
                            markeredgecolor="#222222")  # fmt: skip
            entries[label] = (_ORDER_SIGNAL + order, handle)


def _draw_objects(ax: Axes, scenario: Scenario, b: int, t: int, entries: dict) -> None:
    """Trails, the SDC's logged path, boxes and heading ticks of the objects valid at t."""
    log, objects = scenario.log, scenario.objects
    sdc = int(objects.sdc_index[b])
    valid = _np(log.valid[b])  # (A, T)
    xy_all = _np(log.xyz[b, :, :, :2]).astype(np.float64)  # (A, T, 2)
    types = _np(objects.object_type[b])  # (A,)
    slots = np.flatnonzero(valid[:, t])
    slots = np.concatenate([slots[slots != sdc], slots[slots == sdc]])  # the SDC last: drawn on top
    is_sdc = slots == sdc
    colours = [SDC_COLOR if a == sdc else OBJECT_STYLE.get(int(types[a]), OBJECT_STYLE[4])[0] for a in slots]
    rgba = np.array([to_rgba(c) for c in colours]).reshape(-1, 4)  # (n, 4)

    # trails over the last TRAIL_STEPS steps: segments between consecutive valid steps
    lo = max(0, t - TRAIL_STEPS)
    if t > lo and slots.size:
        pos = xy_all[slots, lo : t + 1]  # (n, k+1, 2)
        ok = valid[slots, lo:t] & valid[slots, lo + 1 : t + 1]  # (n, k)
        segs = np.stack([pos[:, :-1], pos[:, 1:]], axis=2)[ok]  # (m, 2, 2)
        seg_rgba = np.repeat(rgba[:, None], ok.shape[1], axis=1)[ok]  # (m, 4)
        seg_rgba[:, 3] = 0.35
        ax.add_collection(LineCollection(segs, colors=seg_rgba, linewidths=1.2, zorder=4.0, gid="trails"))

    sdc_path = xy_all[sdc, valid[sdc]]  # (k, 2), all valid steps; under the boxes
    if len(sdc_path):
        ax.plot(sdc_path[:, 0], sdc_path[:, 1], color=SDC_COLOR, linewidth=1.4, linestyle=(0, (4, 3)), alpha=0.9,
                zorder=4.5, gid="sdc-path")  # fmt: skip
        entries[SDC_PATH_LABEL] = (_ORDER_SDC + 1, Line2D([], [], color=SDC_COLOR, linewidth=1.4, linestyle="--"))
    if not slots.size:
        return

    dims = _np(log.dims[b])[slots].astype(np.float64)  # (n, 3)
    yaw = _np(log.yaw[b, slots, t]).astype(np.float64)  # (n,)
    centre = xy_all[slots, t]  # (n, 2)
    face = rgba.copy()
    face[:, 3] = BOX_FACE_ALPHA
    widths = np.where(is_sdc, 2.0, 0.9)
    t64 = lambda v: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float64))  # noqa: E731
    boxes = box_corners(t64(centre[:, 0]), t64(centre[:, 1]), t64(yaw), t64(dims[:, 0]), t64(dims[:, 1])).numpy()
    ax.add_collection(PolyCollection(boxes, facecolors=face, edgecolors=rgba, linewidths=widths, zorder=5.0,
                                     gid="objects"))  # fmt: skip
    # heading tick: from the centre through the front edge, a little beyond it (1 m for the SDC)
    heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)  # (n, 2)
    tip = centre + heading * (0.5 * dims[:, :1] + np.where(is_sdc, 1.0, 0.3)[:, None])
    ax.add_collection(LineCollection(np.stack([centre, tip], axis=1), colors=rgba, linewidths=widths, zorder=5.5,
                                     gid="headings"))  # fmt: skip
    for k in sorted({int(x) if int(x) in OBJECT_STYLE else 4 for x in types[slots[~is_sdc]]}):
        colour, label = OBJECT_STYLE[k]
        entries[label] = (_ORDER_OBJECT + k, _box_handle(colour, 0.9))
    if is_sdc[-1]:
        ax.plot(*centre[-1], marker="o", markersize=3.5, color="white", markeredgecolor=SDC_COLOR, zorder=5.6,
                gid="sdc-dot")  # fmt: skip
        entries[SDC_LABEL] = (_ORDER_SDC, _box_handle(SDC_COLOR, 2.0))


def _window(scenario: Scenario, b: int, t: int, view: float | None, polylines: dict) -> tuple[float, float, float]:
    """(centre x, centre y, half-width) [m]: +-view around the SDC, or a square around the roadgraph."""
    sdc = int(scenario.objects.sdc_index[b])
    valid = _np(scenario.log.valid[b])  # (A, T)
    xy = _np(scenario.log.xyz[b, :, :, :2]).astype(np.float64)  # (A, T, 2)
    if view is not None:
        steps = np.flatnonzero(valid[sdc])
        if steps.size:  # at t, else at the SDC's valid step nearest to t
            cx, cy = xy[sdc, steps[np.argmin(np.abs(steps - t))]]
            return float(cx), float(cy), view
    pts = np.concatenate([lines for v in polylines.values() for lines in v]) if polylines else xy[valid]
    if not len(pts):  # nothing valid at all
        return 0.0, 0.0, view or 50.0
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    (cx, cy), half = (lo + hi) / 2, float((hi - lo).max()) / 2 + FIT_MARGIN
    return float(cx), float(cy), half


def _draw(ax: Axes, scenario: Scenario, b: int, t: int, view: float | None, title: str | None) -> dict:
    """Draw everything but the legend; returns {label: (order, handle)} of what was drawn."""
    _check(scenario, b, t, view)
    entries: dict[str, tuple[int, object]] = {}
    polylines = roadgraph_polylines(scenario, b)
    _draw_roadgraph(ax, polylines, entries)
    _draw_signals(ax, scenario, b, t, entries)
    _draw_objects(ax, scenario, b, t, entries)
    cx, cy, half = _window(scenario, b, t, view, polylines)
    ax.set_xlim(cx - half, cx + half)
    ax.set_ylim(cy - half, cy + half)
    ax.set_aspect("equal", adjustable="box")
    ax.set_facecolor("white")
    ax.set_xlabel("x [m]", fontsize=8)
    ax.set_ylabel("y [m]", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.ticklabel_format(useOffset=False, style="plain")
    name = title if title is not None else scenario.scenario_id[b]
    # two lines, left-aligned: a long episode title would be cut off above the square axes
    ax.set_title(f"{name}\nt = {t} ({(t - CURRENT_STEP) * DT:+.1f} s)", fontsize=9, loc="left")
    return entries


def _box_handle(colour: str, lw: float) -> Patch:
    return Patch(facecolor=to_rgba(colour, BOX_FACE_ALPHA), edgecolor=colour, linewidth=lw)


def _sorted(entries: dict) -> tuple[list, list[str]]:
    items = sorted(entries.items(), key=lambda kv: kv[1][0])
    return [h for _, (_, h) in items], [label for label, _ in items]


def draw_scenario(
    ax: Axes, scenario: Scenario, b: int, t: int = CURRENT_STEP, *, view: float | None = 60.0, title: str | None = None
) -> None:
    """Draw scenario `b` of the batch at step `t` on `ax`, with a legend to the right of the axes.

    `view`: half-width [m] of the square window centred on the SDC at t; None fits the roadgraph.
    `title`: replaces the scenario id in the title (the step is always shown).
    Raises IndexError for `b` outside the batch, InputError for `t` outside the steps or view <= 0.
    """
    handles, labels = _sorted(_draw(ax, scenario, b, t, view, title))
    if handles:
        ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False,
                  handlelength=2.4, borderaxespad=0.0)  # fmt: skip


def _save(fig: Figure, path: Path, dpi: int) -> Path:
    path = Path(path)
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, facecolor="white")
    return path


def render_scenario_png(
    scenario: Scenario, b: int, path: Path, t: int = CURRENT_STEP, view: float | None = 60.0, dpi: int = 120
) -> Path:
    """One picture of scenario `b` at step `t` as a PNG at `path` (written atomically); returns `path`."""
    fig = Figure(figsize=(8.6, 6.4), layout="constrained")
    draw_scenario(fig.add_subplot(), scenario, b, t, view=view)
    return _save(fig, path, dpi)


def render_grid_png(
    panels: Sequence[tuple[Scenario, int, str]],
    path: Path,
    t: int = CURRENT_STEP,
    view: float | None = 60.0,
    cols: int = 3,
    dpi: int = 110,
) -> Path:
    """Panels (scenario batch, index, title) in a grid of `cols` columns, one shared legend; a PNG at `path`."""
    if not panels:
        raise InputError("no panels to render")
    if cols < 1:
        raise InputError(f"cols must be >= 1 (got {cols})")
    cols = min(cols, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig = Figure(figsize=(4.4 * cols + 1.8, 4.5 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    entries: dict = {}
    for ax, (scenario, b, title) in zip(axes, panels, strict=False):
        entries.update(_draw(ax, scenario, b, t, view, title))
    for ax in axes[len(panels) :]:
        ax.set_axis_off()
    handles, labels = _sorted(entries)
    if handles:
        fig.legend(handles, labels, loc="outside right upper", fontsize=8, frameon=False, handlelength=2.4)
    return _save(fig, path, dpi)


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
_MAX_NAME = 150  # characters of the id kept in a file name (file systems allow 255 bytes)


def png_name(scenario_id: str) -> str:
    """File stem for a scenario id: characters other than letters, digits, '.', '_', '-' become '_'.

    A leading '.' becomes '_' (no hidden files, no '..'); an id longer than 150 characters is cut
    and given 8 hex digits of its SHA-1, so distinct long ids keep distinct names.
    """
    stem = _UNSAFE.sub("_", scenario_id) or "_"
    if stem.startswith("."):
        stem = "_" + stem[1:]
    if len(stem) > _MAX_NAME:
        stem = f"{stem[:_MAX_NAME]}-{_digest(scenario_id)}"
    return stem


def _digest(text: str) -> str:
    return hashlib.sha1(text.encode("utf-8")).hexdigest()[:8]


def _choose(store: ScenarioStore, split: str, ids: list[str] | None, match: str | None, limit: int | None) -> list:
    known = store.ids(split)  # raises InputError for a split the store lacks
    if ids is not None:
        present = set(known)
        missing = [i for i in ids if i not in present]
        if missing:
            raise InputError(f"{store.root}: split '{split}' has no scenario {missing[0]!r}")
        chosen = list(dict.fromkeys(ids))  # in the given order, duplicates once
    else:
        chosen = known
    if match is not None:
        try:
            pattern = re.compile(match)
        except re.error as exc:
            raise InputError(f"match: not a regular expression: {match!r} ({exc})") from None
        chosen = [i for i in chosen if pattern.search(i)]
    if limit is not None:
        if limit < 0:
            raise InputError(f"limit must be >= 0 (got {limit})")
        chosen = chosen[:limit]
    return chosen


def render_store(
    store: Path,
    split: str,
    out_dir: Path,
    *,
    ids: list[str] | None = None,
    match: str | None = None,
    limit: int | None = None,
    t: int = CURRENT_STEP,
    view: float | None = 60.0,
) -> list[Path]:
    """One PNG per chosen scenario of `split` in `out_dir` (`png_name(id)`.png); returns the paths in order.

    Chosen: `ids` (in that order; each must be in the split) or the whole split in store order,
    then those whose id matches the regular expression `match` (re.search: a plain substring
    works), then the first `limit`. Existing PNGs of the same names are replaced. Raises
    InputError for a missing store or split, an unknown id, a bad pattern, limit < 0, a bad t/view.
    """
    reader = ScenarioStore(store)
    chosen = _choose(reader, split, ids, match, limit)
    if not chosen:
        return []
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names: dict[str, str] = {}
    taken: set[str] = set()
    for sid in chosen:  # distinct ids that sanitise alike (or differ only in case) get a digest suffix
        stem = png_name(sid)
        if stem.lower() in taken:
            stem = f"{stem}-{_digest(sid)}"
        taken.add(stem.lower())
        names[sid] = stem
    paths = []
    for batch in reader.batches(split, RENDER_BATCH, ids=chosen, prefetch=1):
        for b, sid in enumerate(batch.scenario_id):
            paths.append(render_scenario_png(batch, b, out_dir / f"{names[sid]}.png", t=t, view=view))
    return paths
