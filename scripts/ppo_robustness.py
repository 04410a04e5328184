"""Robustness to Ego-Shifting as a paired comparison: how many AR points each planner loses from the
unshifted setting to a shifted one, and whether PPO loses fewer than IL, over the same scenarios
and the same shifts.

    .venv/bin/python scripts/ppo_robustness.py IL_UNSHIFTED IL_SHIFTED PPO_UNSHIFTED PPO_SHIFTED [...]

Each argument is an `ecd eval` output directory, RUN#PLANNER where it holds several planners (the
first pair is the baseline, every further pair is compared with it). Per scenario: loss =
AR(unshifted) − AR(shifted), with AR the protocol's primary metric column (full-episode: AR[95:75],
end-at-arrival: AR); the table
gives each planner's mean loss and the paired difference of losses to the baseline's, with 95 %
intervals (normal, over scenarios). Shifts are a function of (scenario, seed, setting), so the
shifted runs of both planners faced the same shifts (checked).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.evaluate import table_protocol
from pipeline.util.stats import paired_difference
from sim.protocol import primary


def _episodes(spec: str):
    """(planner, metric name, {scenario: (value, shift)}) of RUN or RUN#PLANNER."""
    run, _, planner = spec.partition("#")
    t = pq.read_table(Path(run) / "episodes.parquet")
    if planner:
        t = t.filter(pc.equal(t.column("planner"), planner))
    planners = set(t.column("planner").to_pylist())
    if len(planners) != 1:
        raise SystemExit(f"{spec}: holds planners {sorted(planners)}; name one as RUN#PLANNER")
    protocol = table_protocol(t, run)
    col = primary(protocol).column
    cols = [t.column(c).to_pylist() for c in ("scenario_id", col, "shift_dx", "shift_dy", "shift_dyaw")]
    return (
        planners.pop(),
        primary(protocol).name,
        {sid: (float(v), (dx, dy, dw)) for sid, v, dx, dy, dw in zip(*cols, strict=True)},
    )


def main(args: list[str]) -> str:
    if len(args) < 4 or len(args) % 2:
        raise SystemExit(__doc__)
    pairs = [(_episodes(a), _episodes(b)) for a, b in zip(args[::2], args[1::2], strict=True)]
    ids = sorted(set.intersection(*(set(x[2]) & set(y[2]) for x, y in pairs)))
    metric = pairs[0][0][1]
    shifted = [y[2] for _, y in pairs]
    for other in shifted[1:]:
        if any(other[i][1] != shifted[0][i][1] for i in ids):
            raise SystemExit("the shifted runs faced different shifts: they cannot be paired")
    losses = [np.array([x[2][i][0] - y[2][i][0] for i in ids]) * 100 for x, y in pairs]
    lines = [f"Loss of {metric} from the unshifted to the shifted setting, per scenario ({len(ids)} scenarios, "
             f"the same shifts for every planner); percentage points, 95 % intervals.", "",
             f"| planner | {metric} unshifted | {metric} shifted | loss | loss − baseline's loss |",
             "|---|---|---|---|---|"]  # fmt: skip
    for k, ((x, y), loss) in enumerate(zip(pairs, losses, strict=True)):
        a = np.mean([x[2][i][0] for i in ids]) * 100
        b = np.mean([y[2][i][0] for i in ids]) * 100
        m = paired_difference(loss, np.zeros_like(loss))
        if k == 0:
            diff = "baseline"
        else:
            d = paired_difference(loss, losses[0])
            diff = f"{d.diff:+.2f} [{d.low:+.2f}, {d.high:+.2f}]" + (" n.s." if d.low <= 0 <= d.high else "")
        lines.append(f"| {x[0]} | {a:.2f} | {b:.2f} | {m.diff:.2f} [{m.low:.2f}, {m.high:.2f}] | {diff} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(main(sys.argv[1:]))
