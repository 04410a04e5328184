"""SNE-Sampling against random subsets, paired: one row per (trainer, K, seed, agent setting) with both
methods' AR and the paired difference SNE − random over the same validation scenarios, then the mean
over seeds (the difference of the per-scenario means over seeds, its interval over scenarios).

    .venv/bin/python scripts/sne_table.py runs/sne [--trainer ppo|il] > runs/sne/sne-vs-random-ppo.md

Reads RUNS/eval-{trainer}-{sne,random}-{K}-s{seed}-{agents}/episodes.parquet (scripts/sne_synthetic.sh);
pairs missing either method are left out. AR is the protocol's primary metric (full-episode: AR[95:75]),
intervals are 95 % (Wilson for the rates, normal for the paired differences).
"""

from __future__ import annotations

import argparse
import re
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from pipeline.evaluate import table_protocol
from pipeline.util.stats import paired_difference, wilson
from sim.protocol import primary

_RUN = re.compile(
    r"^eval-(?P<trainer>ppo|il)-(?P<method>sne|random)-(?P<k>\d+)-s(?P<seed>\d+)-(?P<agents>log|reactive)$"
)


def _scores(run: Path) -> tuple[str, dict[str, float]]:
    t = pq.read_table(run / "episodes.parquet")
    metric = primary(table_protocol(t, run))
    return metric.name, dict(zip(t.column("scenario_id").to_pylist(), t.column(metric.column).to_pylist(), strict=True))


def _fmt(d) -> str:
    return f"{d.diff:+.2f} [{d.low:+.2f}, {d.high:+.2f}]" + (" n.s." if d.low <= 0 <= d.high else "")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", type=Path)
    ap.add_argument("--trainer", default="ppo", choices=("ppo", "il"))
    args = ap.parse_args()
    found = defaultdict(dict)  # (k, agents, seed) -> method -> scores
    metric = "AR"
    for run in sorted(args.runs.iterdir()):
        m = _RUN.match(run.name)
        if not m or m["trainer"] != args.trainer or not (run / "episodes.parquet").is_file():
            continue
        metric, scores = _scores(run)
        found[(int(m["k"]), m["agents"], int(m["seed"]))][m["method"]] = scores
    lines = [f"{args.trainer.upper()} on SNE-sampled against random subsets: {metric} [%], 95 % intervals; "
             "Δ = SNE − random, paired over the same validation scenarios.", "",
             f"| K | agents | seed | SNE {metric} | random {metric} | Δ SNE − random |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    by_setting = defaultdict(list)
    for (k, agents, seed), methods in sorted(found.items()):
        if set(methods) != {"sne", "random"}:
            continue
        ids = sorted(set(methods["sne"]) & set(methods["random"]))
        a, b = (np.array([methods[x][i] for i in ids]) * 100 for x in ("sne", "random"))
        wa, wb = (wilson(float(v.sum() / 100), v.size).scaled(100) for v in (a, b))
        lines.append(f"| {k} | {agents} | {seed} | {wa.value:.2f} [{wa.low:.2f}, {wa.high:.2f}] | "
                     f"{wb.value:.2f} [{wb.low:.2f}, {wb.high:.2f}] | {_fmt(paired_difference(a, b))} |")  # fmt: skip
        by_setting[(k, agents)].append((a, b))
    for (k, agents), pairs in sorted(by_setting.items()):
        if len(pairs) < 2:
            continue
        a, b = np.mean([p[0] for p in pairs], axis=0), np.mean([p[1] for p in pairs], axis=0)
        lines.append(f"| {k} | {agents} | mean of {len(pairs)} | {a.mean():.2f} | {b.mean():.2f} | "
                     f"{_fmt(paired_difference(a, b))} |")  # fmt: skip
    print("\n".join(lines))


if __name__ == "__main__":
    main()
