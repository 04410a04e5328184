"""Issue 40's arms side by side, from their logs: held200 AR[95:75] and PR against env-steps (a
plot), and a markdown table of where each run stands (held200 at 0, 0.5, 1, 2 M env-steps and at
its end, the entropy, the anchor's KL and the sampled training AR over its last 20 iterations).

    python scripts/anchor_curves.py RUNS_DIR ARM... [--plot PNG] [--val]

RUNS_DIR holds ARM-s0, ARM-s1, ... (scripts/ppo_anchor.sh's runs/anchor, or results/anchor). --val:
instead, each seed's RUN/best on the validation scenarios against its IL start, per agent setting,
from report-ARM-sS-AGENTS.csv (`bash scripts/ppo_anchor.sh report ARM`)."""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

MARKS = (0, 500_000, 1_000_000, 2_000_000)


def _rows(path: Path) -> list[dict]:
    return list(csv.DictReader(path.open())) if path.is_file() else []


def _at(val: list[dict], steps: int) -> str:
    """held200 AR at the validation nearest to `steps` env-steps (within 64 K), '–' if none."""
    near = [r for r in val if abs(int(r["env_steps"]) - steps) <= 64_000]
    return near[0]["AR[95:75]"] if near else "–"


def _tail_mean(it: list[dict], column: str, n: int = 20) -> str:
    vals = [float(r[column]) for r in it[-n:] if r.get(column) not in (None, "")]
    return f"{sum(vals) / len(vals):.3g}" if vals else "–"


def table(root: Path, arms: list[str]) -> str:
    head = ("| arm | seed | " + " | ".join(f"held200 at {m / 1e6:g} M" for m in MARKS)
            + " | at its end (env-steps) | best (env-steps) | PR end | entropy end | anchor KL end "
            "| sampled training AR, last 20 it. |")  # fmt: skip
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for arm in arms:
        for run in sorted(root.glob(f"{arm}-s[0-9]")):
            val, it = _rows(run / "validation.csv"), _rows(run / "iterations.csv")
            if not val:
                continue
            best = max(val, key=lambda r: float(r["AR[95:75]"]))
            last = val[-1]
            lines.append(
                f"| {arm} | {run.name[-1]} | " + " | ".join(_at(val, m) for m in MARKS)
                + f" | {last['AR[95:75]']} ({int(last['env_steps']) / 1e6:.2f} M) "
                f"| {best['AR[95:75]']} ({int(best['env_steps']) / 1e6:.2f} M) | {float(last['PR']):.1f} "
                f"| {_tail_mean(it, 'entropy', 5)} | {_tail_mean(it, 'anchor_kl', 5)} | {_tail_mean(it, 'AR[95:75]')} |"
            )  # fmt: skip
    return "\n".join(lines)


def val_table(root: Path, arms: list[str]) -> str:
    """Per arm and seed: RUN/best's AR[95:75] on the validation scenarios and its paired difference
    to the IL start (95 % interval), log replay and reactive agents, and ΔPR."""
    head = "| arm | seed | log AR | Δ vs IL, log | reactive AR | Δ vs IL, reactive | ΔPR log / reactive |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for arm in arms:
        for seed in (0, 1):
            cells, dpr = [], []
            for agents in ("log", "reactive"):
                rows = _rows(root / f"report-{arm}-s{seed}-{agents}.csv")
                row = next((r for r in rows if r["planner"].startswith("ppo-")), None)
                if row is None:
                    cells += ["–", "–"]
                    continue
                f = lambda k, r=row: float(r[k])  # noqa: E731
                sig = "" if row["dAR[95:75]_significant"] == "true" else " n.s."
                cells += [
                    f"{f('AR[95:75]'):.1f}",
                    f"{f('dAR[95:75]'):+.1f} [{f('dAR[95:75]_low'):+.1f}, {f('dAR[95:75]_high'):+.1f}]{sig}",
                ]
                dpr.append(f"{f('dPR'):+.2f}")
            if any(c != "–" for c in cells):
                lines.append(f"| {arm} | {seed} | " + " | ".join(cells) + f" | {' / '.join(dpr) or '–'} |")
    return "\n".join(lines)


def plot(root: Path, arms: list[str], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    if len(arms) > len(colours):  # one colour per arm
        colours = [plt.get_cmap("tab20")(i) for i in range(20)]
    for k, arm in enumerate(arms):
        for run in sorted(root.glob(f"{arm}-s[0-9]")):
            val = _rows(run / "validation.csv")
            if not val:
                continue
            x = [int(r["env_steps"]) / 1e6 for r in val]
            style = "-" if run.name.endswith("s0") else "--"
            for ax, col in zip(axes, ("AR[95:75]", "PR"), strict=True):
                label = arm if run.name.endswith("s0") else None
                ax.plot(x, [float(r[col]) for r in val], style, color=colours[k % len(colours)], label=label)
    for ax, col in zip(axes, ("held200 AR[95:75] [%]", "held200 PR [%]"), strict=True):
        ax.set_xlabel("env-steps [M]")
        ax.set_ylabel(col)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, title="seed 0 solid, 1 dashed", title_fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("arms", nargs="+")
    ap.add_argument("--plot", type=Path)
    ap.add_argument("--val", action="store_true")
    args = ap.parse_args()
    print(val_table(args.root, args.arms) if args.val else table(args.root, args.arms))
    if args.plot:
        plot(args.root, args.arms, args.plot)


if __name__ == "__main__":
    main()
