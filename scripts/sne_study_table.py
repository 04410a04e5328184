"""The SNE study's summary table: SNE − random per trainer, K and agent setting, for the episode mean,
the class mean and each rare class, from the CSVs of `ecd report --mode sne-vs-random`.

    .venv/bin/python scripts/sne_study_table.py runs/sne-longtail [--rare stationary,turning_left,...]

Reads RUNS/sne-vs-random-{il,ppo}.csv (the mean-of-seeds rows) and RUNS/sne-vs-random-{il,ppo}-by-class.csv
(scripts/sne_longtail.sh's report step) and prints one Markdown row per trainer, K and agent setting:
each cell is Δ = SNE − random in AR[95:75] points with its 95 % interval, paired over the validation
scenarios and averaged over the seeds; a * marks an interval that excludes 0.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

_DEFAULT_RARE = "stationary,turning_left,turning_right,u_turn_left,roundabout,tjunction"


def _cell(row: dict[str, str]) -> str:
    diff, low, high = (float(row[c]) for c in ("diff", "diff_low", "diff_high"))
    star = "*" if row["diff_significant"] == "true" else ""
    return f"{diff:+.1f} [{low:+.1f}, {high:+.1f}]{star}"


def study_rows(runs: Path, rare: list[str]) -> list[str]:
    lines = []
    for trainer in ("il", "ppo"):
        overall, by_class = runs / f"sne-vs-random-{trainer}.csv", runs / f"sne-vs-random-{trainer}-by-class.csv"
        if not overall.is_file() or not by_class.is_file():
            continue
        means = {(r["k"], r["agents"]): r for r in csv.DictReader(overall.open()) if r["seed"] == ""}
        # class names are unique across intentions and families but for "class mean": keep the intentions' one
        classes = {(r["k"], r["agents"], r["class"]): r for r in csv.DictReader(by_class.open())
                   if r["by"] == "intention" or r["class"] != "class mean"}  # fmt: skip
        for (k, agents), mean in sorted(means.items(), key=lambda kv: (int(kv[0][0]), kv[0][1])):
            cells = [trainer.upper(), k, agents, _cell(mean), _cell(classes[(k, agents, "class mean")])]
            cells += [_cell(classes[(k, agents, label)]) if (k, agents, label) in classes else "—" for label in rare]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", type=Path)
    ap.add_argument("--rare", default=_DEFAULT_RARE, help="the classes to show, comma-separated")
    args = ap.parse_args()
    rare = args.rare.split(",")
    head = ["trainer", "K", "agents", "episode mean", "class mean", *rare]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    print("\n".join(study_rows(args.runs, rare)))


if __name__ == "__main__":
    main()
