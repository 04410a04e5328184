"""The house: ecd's modules by floor and every import between them, drawn from the source.

    .venv/bin/python scripts/draw_house.py [--out docs/img/house.png]

Floors, bottom up: sim/, model/, pipeline's rooms (util, womd, store, synth, viz, episodes,
tokens, training), the stages (each top-level pipeline/*.py, one box each), the commands that run
stages (workflows, bench), cli. A box is a package room or a stage module; an arrow is at least
one import statement (function-local ones included) from a module of one box to a module of
another. Stage-to-stage arrows would be drawn red; tests/test_layers.py fails on any. Prints the
edge counts. Reads the source with `ast` only: it imports nothing of ecd.
"""

from __future__ import annotations

import argparse
import ast
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOMS = ("util", "womd", "store", "synth", "viz", "episodes", "tokens", "training", "workflows", "bench")
FLOOR = {"sim": 0, "model": 1, "util": 2, "womd": 3, "store": 4, "synth": 5, "viz": 5, "episodes": 6, "tokens": 6,
         "training": 6, "stage": 7, "workflows": 8, "bench": 8, "cli": 9}  # fmt: skip


def box_of(module: str) -> str:
    """The box a dotted module belongs to: sim, model, cli, a pipeline room, or pipeline.<stage>."""
    parts = module.split(".")
    if parts[0] != "pipeline":
        return parts[0]
    if len(parts) > 1 and parts[1] in ROOMS:
        return parts[1]
    return "pipeline." + parts[1] if len(parts) > 1 else "pipeline"


def floor_of(box: str) -> int:
    return FLOOR["stage"] if box.startswith("pipeline.") else FLOOR[box]


def modules() -> list[tuple[str, Path]]:
    files = [REPO / "cli.py"] + [f for pkg in ("sim", "model", "pipeline") for f in sorted((REPO / pkg).rglob("*.py"))]
    out = []
    for f in files:
        rel = f.relative_to(REPO).with_suffix("")
        parts = list(rel.parts[:-1]) if rel.name == "__init__" else list(rel.parts)
        out.append((".".join(parts), f))
    return out


def edges() -> Counter:
    """(from box, to box) -> import statements."""
    found: Counter = Counter()
    for module, path in modules():
        src = box_of(module)
        if src == "pipeline":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                base = node.module
                targets = [f"{base}.{a.name}" for a in node.names] if base == "pipeline" else [base]
            for target in targets:
                if target.split(".")[0] in ("sim", "model", "pipeline", "cli"):
                    dst = box_of(target)
                    if dst != src and dst != "pipeline":
                        found[(src, dst)] += 1
    return found


def draw(found: Counter, out: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    boxes = sorted({b for e in found for b in e} | {box_of(m) for m, _ in modules()} - {"pipeline"})
    by_floor: dict[int, list[str]] = {}
    for b in boxes:
        by_floor.setdefault(floor_of(b), []).append(b)
    pos = {}
    for y, row in by_floor.items():
        for i, b in enumerate(row):
            pos[b] = ((i + 1) / (len(row) + 1), y)
    fig = Figure(figsize=(16, 10), constrained_layout=True)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    stage_to_stage = 0
    for (a, b), n in found.items():
        (x0, y0), (x1, y1) = pos[a], pos[b]
        bad = a.startswith("pipeline.") and b.startswith("pipeline.")
        stage_to_stage += bad
        ax.annotate("", xy=(x1, y1 + 0.12), xytext=(x0, y0 - 0.12),
                    arrowprops={"arrowstyle": "->", "color": "#d62728" if bad else "#9aa5b1", "lw": 0.5 + 0.1 * n,
                                "alpha": 0.9 if bad else 0.45, "shrinkA": 2, "shrinkB": 2})  # fmt: skip
    for b, (x, y) in pos.items():
        label = b.removeprefix("pipeline.") + (".py" if b.startswith("pipeline.") else "/" if b != "cli" else ".py")
        color = "#fde2b8" if b.startswith("pipeline.") else "#cfe3f7" if b in ROOMS else "#e3e3e3"
        ax.text(x, y, label, ha="center", va="center", fontsize=8,
                bbox={"boxstyle": "round,pad=0.3", "fc": color, "ec": "#555555", "lw": 0.6})  # fmt: skip
    names = {0: "sim", 1: "model", 2: "pipeline/util", 3: "womd", 4: "store", 5: "synth, viz",
             6: "episodes, tokens, training", 7: "stages", 8: "workflows, bench", 9: "cli"}  # fmt: skip
    for y, name in names.items():
        ax.text(-0.02, y, name, ha="right", va="center", fontsize=9, color="#333333")
    ax.set_xlim(-0.2, 1.02)
    ax.set_ylim(-0.6, 9.6)
    ax.axis("off")
    ax.set_title(f"ecd's house: {sum(found.values())} imports between boxes, every one pointing down a floor; "
                 f"{stage_to_stage} from one stage to another", fontsize=11)  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "img" / "house.png")
    args = ap.parse_args()
    found = edges()
    draw(found, args.out)
    up = sum(n for (a, b), n in found.items() if floor_of(b) > floor_of(a))
    across = sum(n for (a, b), n in found.items() if a.startswith("pipeline.") and b.startswith("pipeline."))
    print(f"{len(found)} box-to-box edges, {sum(found.values())} imports: {up} up a floor, {across} stage to stage; "
          f"wrote {args.out}")  # fmt: skip


if __name__ == "__main__":
    main()
