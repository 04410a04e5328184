"""The quickstart's report: OUT/report.md, and OUT/report.html with every picture embedded.

Both come from one list of blocks (headings, paragraphs, tables, pictures; pipeline/util/document.py),
so they say the same.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq

from pipeline.util.atomic import atomic_path
from pipeline.util.document import Block, to_html, to_markdown
from pipeline.workflows.replan import COUNTS, SHIFT_LEVELS, Sizes

PLANNER_LABELS = {"expert": "expert (log)", "idm": "IDM", "il-bicycle": "IL-bicycle", "il-waypoints": "IL-waypoints",
                  "ppo": "PPO-bicycle (SNE subset)"}  # fmt: skip


def planner_key(planner_column: str) -> str:
    """The report's planner name of an episodes table's `planner` value ("ppo-bicycle:ppo" -> "ppo")."""
    return planner_column.split(":", 1)[1] if ":" in planner_column else planner_column


# ---------------------------------------------------------------------------------------- pictures


# Which episodes show the most: a turn before going straight, a stationary SDC (whose "arrival" is
# standing still) last
_SHOWCASE_ORDER = ("turning_left", "turning_right", "u_turn_left", "u_turn_right", "straight")


def pick_examples(episodes: Path, planner: str) -> dict[str, str]:
    """Scenario ids of one success and one failure of `planner` in an episodes table ("success",
    "failure"; a kind is missing when no episode is of it). A success arrives without a collision
    or offroad; a failure collides or leaves the road. Of each kind the first in store order of
    the most telling manoeuvre (_SHOWCASE_ORDER, then any other)."""
    t = pq.read_table(episodes).to_pylist()
    mine = [r for r in t if planner_key(r["planner"]) == planner]

    def rank(r: dict) -> int:
        intention = r.get("intention")
        return _SHOWCASE_ORDER.index(intention) if intention in _SHOWCASE_ORDER else len(_SHOWCASE_ORDER)

    out: dict[str, tuple[int, str]] = {}
    for r in mine:
        failed = bool(r["collision"] or r["offroad"])
        if not failed and not r["arrived"]:
            continue
        kind = "failure" if failed else "success"
        if kind not in out or rank(r) < out[kind][0]:
            out[kind] = (rank(r), r["scenario_id"])
    return {kind: sid for kind, (_, sid) in out.items()}


def render_examples(qs, out_dir: Path) -> None:
    """PNG filmstrips of a success and a failure of the PPO planner, reactive agents."""
    from pipeline.render import render_episodes

    source = qs.eval_dir("reactive")
    picks = pick_examples(source / "episodes.parquet", "ppo")
    out_dir.mkdir(parents=True, exist_ok=True)
    for kind, sid in picks.items():
        paths = render_episodes(source, out_dir / kind, [sid], False, None, "png", qs.cfg.device, planner="ppo")
        if paths:
            (out_dir / f"{kind}.json").write_text(json.dumps({"scenario_id": sid, "path": str(paths[0])}))


def shift_figure(rows: list[dict], path: Path, metric: str) -> None:
    """AR of each learned planner without a shift, under LIGHT and under HEAVY (reactive agents)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 3.4), constrained_layout=True)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    levels = ["none", "light", "heavy"]
    for i, name in enumerate(("il-bicycle", "il-waypoints", "ppo")):
        pts = [r for r in rows if r["key"] == name and r["agents"] == "reactive"]
        by = {r["level"]: r for r in pts}
        xs = [j for j, lv in enumerate(levels) if lv in by]
        if not xs:
            continue
        ys = [by[levels[j]][metric] for j in xs]
        lo = [by[levels[j]][f"{metric}_low"] for j in xs]
        hi = [by[levels[j]][f"{metric}_high"] for j in xs]
        colour = ("#1f77b4", "#2ca02c", "#d62728")[i]
        ax.plot(xs, ys, marker="o", color=colour, label=PLANNER_LABELS[name])
        ax.fill_between(xs, lo, hi, color=colour, alpha=0.15, lw=0)
    ax.set_xticks(range(3), ["no shift", "LIGHT (1 m, 4°)", "HEAVY (5 m, 20°)"])
    ax.set_ylabel(f"{metric} [%]")
    ax.set_title("Ego-Shifting, reactive agents (95 % intervals)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)


# ---------------------------------------------------------------------------------------- tables


def summary_rows(qs) -> tuple[list[dict], list[str]]:
    """One row per (planner, setting) of every quickstart evaluation, with the protocol's metrics."""
    from pipeline.episodes.tables import summarize
    from pipeline.report import load_groups

    rows, names = [], []
    for folder in qs.settings():
        d = qs.eval_dir(folder)
        if not (d / "episodes.parquet").is_file():
            continue
        for g in load_groups([d]):
            est = summarize(g.episodes, g.protocol)
            names = list(est)
            level = "none" if g.shift == "none" else folder.split("-", 1)[1]
            row = {"key": planner_key(g.planner), "agents": g.agents, "level": level, "episodes": g.episodes.num_rows}
            for m, e in est.items():
                row |= {m: e.value, f"{m}_low": e.low, f"{m}_high": e.high}
            rows.append(row)
    return rows, names


def main_table(rows: list[dict], names: list[str]) -> Block:
    """The paper's layout: planners down, settings across, each metric with its interval."""
    settings = [("log", "none", "log replay"), ("reactive", "none", "reactive"),
                ("reactive", "light", "reactive, LIGHT shift"),
                ("reactive", "heavy", "reactive, HEAVY shift")]  # fmt: skip
    header = ("planner", "setting", *[f"{m} [%]" for m in names])
    body = []
    for key, label in PLANNER_LABELS.items():
        for agents, level, setting in settings:
            r = next((r for r in rows if (r["key"], r["agents"], r["level"]) == (key, agents, level)), None)
            if r is None:
                continue
            cells = [f"{r[m]:.1f} [{r[m + '_low']:.1f}, {r[m + '_high']:.1f}]" for m in names]
            body.append((label, setting, *cells))
    return Block("table", rows=(header, *body))


MAIN_EVALUATION = ("reactive", "log")  # the evaluation folders the per-intention table reads: the first there


def main_evaluation(qs) -> Path | None:
    """The folder of the quickstart's main evaluation (MAIN_EVALUATION), None before any has episodes."""
    return next((d for d in map(qs.eval_dir, MAIN_EVALUATION) if (d / "episodes.parquet").is_file()), None)


def intention_blocks(run_dir: Path | None) -> list[Block]:
    """The per-intention table of one evaluation (its folder `run_dir`): for each planner, the primary metric
    (AR[95:75]) and the offroad rate per intention class of the SDC's logged path, in %
    (pipeline/episodes/failures.py); no blocks for None."""
    from pipeline.episodes import failures
    from pipeline.report import load_groups
    from sim.protocol import primary

    if run_dir is None:
        return []
    groups = load_groups([Path(run_dir)])
    metric = primary(groups[0].protocol)
    rows = failures.class_rows(failures.episode_frame([(g.source, g.episodes) for g in groups]), "intention", metric)
    classes = list(dict.fromkeys(r["class"] for r in rows))
    size = {c: next(r["episodes"] for r in rows if r["class"] == c) for c in classes}
    cells = {(r["planner"], r["class"]): f"{r[metric.name]:.1f} / {r['OR']:.1f}" for r in rows}
    order = list(PLANNER_LABELS)
    planners = sorted(dict.fromkeys(r["planner"] for r in rows),
                      key=lambda p: order.index(planner_key(p)) if planner_key(p) in order else len(order))  # fmt: skip
    head = ("planner", *(f"{c} ({size[c]})" for c in classes))
    body = [(PLANNER_LABELS.get(planner_key(p), p), *(cells.get((p, c), "–") for c in classes)) for p in planners]
    note = (f"{metric.name} / OR [%] per intention class of the SDC's logged path ({Path(run_dir).name} "
            "evaluation; episodes per class in brackets). `ecd report --mode failures` breaks the failures down "
            "further.")  # fmt: skip
    return [Block("h2", "Per intention"), Block("p", note), Block("table", rows=(head, *body))]


def _given(name: str, z: Sizes, val: int) -> str:
    """What a stage ran with, of the sizes a re-plan can change."""
    count = next(((f, unit) for stage, f, unit in COUNTS if stage == name), None)
    if count is None:
        return ""
    value = getattr(z, count[0])
    if name != "eval":
        return f"{value:,} {count[1]}"
    shifts = " and ".join(s.upper() for s in z.shifts) or "no"
    return f"{min(value, val)} {count[1]}, {shifts} shifts"


def stage_blocks(qs, planned: dict, stages: dict, records: dict, ran: dict) -> list[Block]:
    """The plan, its re-plans and each stage's seconds against its estimates."""
    plan = qs.plan
    now = qs.estimates_now()
    replans = qs.replans()
    shifts = ran["eval"].shifts
    out = [Block("h2", "Stage times, the plan and its re-plans")]
    if replans:
        why = (
            "The stages ran at another pace than the calibration predicted, so the stages not yet started were "
            "re-planned to end inside the budget: smaller when the run fell behind, back towards the plan when "
            "it was on time again (pipeline/workflows/replan.py):"
        )
        out.append(Block("p", why))
        out += [Block("p", f"{i}. {r.line()}") for i, r in enumerate(replans, 1)]
    else:
        out.append(Block("p", "No re-plan: the run kept inside the budget at the sizes first planned."))
    if len(shifts) < len(SHIFT_LEVELS):
        missing = [lv.upper() for lv in SHIFT_LEVELS if lv not in shifts]
        out.append(Block("p", f"Left out to fit the budget: the {' and '.join(missing)} Ego-Shift evaluation."))
    note = (
        "Seconds of each stage's last run (a resumed stage counts only its last part); the first plan's "
        "estimate; the estimate at the sizes the stage ran with; those sizes, and what a stage left out to "
        "keep its deadline. The report is written after this table."
    )
    out.append(Block("p", note))
    rows = [("stage", "seconds", "first plan", "at its sizes", "ran with"),
            ("calibration", f"{plan.calibration_s:.0f}", "–", "–", "")]  # fmt: skip
    for k, v in stages.items():
        given = "; ".join(filter(None, [_given(k, ran[k], qs.scale.val), *records[k].get("cut", [])]))
        rows.append((k, f"{v:.0f}", f"{planned[k]:.0f}", f"{now[k]:.0f}", given))
    total_now = plan.calibration_s + sum(now[k] for k in planned)
    used = sum(stages.values()) + plan.calibration_s
    rows.append(("all", f"{used:.0f}", f"{plan.total_s:.0f}", f"{total_now:.0f}",
                 f"budget {qs.cfg.budget_minutes * 60:.0f}"))  # fmt: skip
    out.append(Block("table", rows=tuple(rows)))
    return out


def write_report(qs) -> tuple[Path, Path]:
    from pipeline.workflows.quickstart_plan import IL_RECIPES

    out = Path(qs.out)
    rows, names = summary_rows(qs)
    primary = names[0] if names else "AR"
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    shift_png = fig_dir / "ego_shifting.png"
    shift_figure(rows, shift_png, primary)
    planned = {st.name: st.estimate_s for st in qs.stages()}
    records = {p.stem: json.loads(p.read_text()) for p in (out / "stages").glob("*.json")}
    stages = {name: records[name]["seconds"] for name in planned if name in records}  # in pipeline order
    used = sum(stages.values())
    s, plan = qs.scale, qs.plan
    ran = {name: qs.sizes_of(name) for name in planned}
    b, w = ran["il-bicycle"].il_bicycle_epochs, ran["il-waypoints"].il_waypoints_epochs
    epochs = f"{b} epochs" if b == w else f"{b} (bicycle) and {w} (waypoints) epochs"
    spread = f" (of {s.val}, spread evenly over the split)" if ran["eval"].eval_scenarios < s.val else ""
    blocks = [
        Block("h1", "ecd quickstart: EasyChauffeur end to end on generated data"),
        Block(
            "p",
            f"Smoke scale, not a benchmark: {s.train} training and {s.val} validation scenarios from ecd "
            f"synth, IL with the tiny preset for {epochs} ({IL_RECIPES[s.il_recipe].text}), "
            f"PPO for {ran['ppo'].ppo_steps:,} env-steps on K = {s.k} SNE-sampled scenarios, evaluated on "
            f"{min(ran['eval'].eval_scenarios, s.val)} validation scenarios{spread}. Budget {qs.cfg.budget_minutes:g} "
            f"minutes, planned {plan.total_s / 60:.1f} from the rates measured on this machine first, used "
            f"{(used + plan.calibration_s) / 60:.1f} for the calibration and the stages (device {qs.cfg.device}). "
            "The benchmark recipes (scripts/il_synthetic.sh, scripts/ppo_synthetic.sh, scripts/sne_synthetic.sh; "
            "docs/results.md) make the real numbers.",
        ),
        Block("h2", "Closed-loop results (full-episode protocol)"),
        main_table(rows, names),
        Block(
            "p",
            "95 % intervals (Wilson for rates, normal for PR). LIGHT and HEAVY are the paper's Ego-Shift "
            "settings: the SDC's initial position and heading are shifted by Gaussian draws (σ = half the "
            "maximum, clipped at it) of at most 1 m / 4° and 5 m / 20°, the same draws for every planner.",
        ),
        *intention_blocks(main_evaluation(qs)),
        Block("h2", "Ego-Shifting"),
        Block("img", f"{primary} of the learned planners under the Ego-Shift settings", path=shift_png),
        Block("h2", "SNE-Sampling"),
        Block(
            "img",
            f"t-SNE map of the training scenarios' encoder latents, the K = {s.k} chosen marked",
            path=qs.subset.with_suffix(".png"),
        ),
        Block("h2", "Training curves"),
    ]
    for name in ("il-bicycle", "il-waypoints", "ppo"):
        curves = qs.run_dir(name) / "curves.png"
        if curves.is_file():
            blocks.append(Block("img", f"{PLANNER_LABELS[name]} training", path=curves))
    blocks.append(Block("h2", "Rollouts of the PPO planner (reactive agents)"))
    for kind in ("success", "failure"):
        meta = out / "render" / f"{kind}.json"
        if meta.is_file():
            m = json.loads(meta.read_text())
            blocks.append(Block("img", f"a {kind}: {m['scenario_id']}", path=Path(m["path"])))
        else:
            blocks.append(Block("p", f"No {kind} among the PPO planner's episodes."))
    blocks += stage_blocks(qs, planned, stages, records, ran)
    md, page = out / "report.md", out / "report.html"
    with atomic_path(md) as tmp:
        tmp.write_text(to_markdown(blocks, out))
    with atomic_path(page) as tmp:
        tmp.write_text(to_html(blocks, "ecd quickstart"))
    return md, page
