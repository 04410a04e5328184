"""The tables of docs/results.md "Learned planners that take their turns" (issue 39) from the
evaluations scripts/turns.sh writes: per arm (a run with EPOCHS=N is the arm ARM-eN), action
space, preset, seed and agent setting, AR[95:75] with its Wilson interval, the paired difference to
the `base` arm of the same seed (95 % interval over the 200 scenarios), and the offroad rate of the
turning classes.

    .venv/bin/python scripts/turns_table.py RUNS_DIR [ARM ...] [--vs ARM]   (default arms: every one found;
    --vs: pair against that arm instead of base)
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.util.stats import paired_difference, wilson

NAME = re.compile(
    r"^(?P<arm>.+)-(?P<dyn>bicycle|delta)-(?P<preset>[a-z]+)-s(?P<seed>\d+)(?P<epochs>-e\d+)?-eval-(?P<agents>log|reactive)$"
)
CLASSES = ("straight", "turning_right", "u_turn_left", "turning_left")


def load(path: Path) -> dict:
    t = pq.read_table(path / "episodes.parquet").to_pydict()
    order = np.argsort(t["scenario_id"])
    return {k: np.asarray(v)[order] for k, v in t.items()}


def row(ep: dict, base: dict | None) -> list[str]:
    ar = ep["ar_mean"].astype(float)
    w = wilson(float(ar.sum()), len(ar))
    cells = [f"{100 * w.value:.1f} [{100 * w.low:.1f}, {100 * w.high:.1f}]"]
    if base is None:
        cells.append("–")
    else:
        assert (base["scenario_id"] == ep["scenario_id"]).all()
        d = paired_difference(ar, base["ar_mean"].astype(float))
        sig = "" if d.significant else " n.s."
        cells.append(f"{100 * d.diff:+.1f} [{100 * d.low:+.1f}, {100 * d.high:+.1f}]{sig}")
    cells.append(f"{100 * ep['offroad'].mean():.1f}")
    for c in CLASSES:
        pick = ep["intention"] == c
        cells.append(f"{100 * ep['offroad'][pick].mean():.1f}" if pick.any() else "–")
    return cells


def main() -> None:
    args = sys.argv[1:]
    ref = "base"
    if "--vs" in args:
        k = args.index("--vs")
        ref, args = args[k + 1], args[:k] + args[k + 2 :]
    root, wanted = Path(args[0]), set(args[1:])
    runs = {}
    for d in sorted(root.iterdir()):
        m = NAME.match(d.name)
        if m and (d / "episodes.parquet").is_file() and (not wanted or m["arm"] + (m["epochs"] or "") in wanted):
            arm = m["arm"] + (m["epochs"] or "")  # EPOCHS=N runs: the arm ARM-eN
            runs[(arm, m["dyn"], m["preset"], int(m["seed"]), m["agents"])] = load(d)
    head = ["arm", "action space", "preset", "seed", "agents", "AR[95:75] [%]", f"Δ to {ref} (paired)", "OR [%]",
            *(f"OR {c} [%]" for c in CLASSES)]  # fmt: skip
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))

    def order(key: tuple) -> tuple:  # by action space, preset, agents; the reference arm first
        arm, dyn, preset, seed, agents = key
        return dyn, preset, agents, arm != ref, arm, seed

    for (arm, dyn, preset, seed, agents), ep in sorted(runs.items(), key=lambda kv: order(kv[0])):
        base = None if arm == ref else runs.get((ref, dyn, preset, seed, agents))
        print("| " + " | ".join([arm, dyn, preset, str(seed), agents, *row(ep, base)]) + " |")


if __name__ == "__main__":
    main()
