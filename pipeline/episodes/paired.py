"""Paired tables over `ecd eval` episodes besides the comparison table (`ecd report --mode ...`).

- robustness: per planner, how much of the protocol's primary metric (sim/protocol.py `primary`:
  AR[95:75] under full-episode, AR under end-at-arrival) it loses from an unshifted to a shifted
  run, per scenario: loss = AR(unshifted) − AR(shifted), over the scenarios every run holds; and
  the paired difference of its losses to the baseline planner's (the first pair). Shifts are a
  function of (scenario, seed, setting) only, so the unshifted runs of all planners must have faced
  the same shifts, and so must the shifted runs (checked).
- sne-vs-random: SNE-sampled against random subsets, one row per (K, agents, seed) with both
  methods' AR (Wilson intervals) and the paired difference SNE − random over the validation
  scenarios both runs hold; then, per (K, agents) with two seeds or more, the mean over seeds: the
  per-scenario mean over seeds of each method, the difference of those, its interval over scenarios.
  Runs are found by folder name, eval-{trainer}-{sne,random}-{K}-s{seed}-{agents}
  (scripts/sne_synthetic.sh). By class (`class_rows`): per (K, agents), over all its seeds, the same
  paired difference within each intention class and each network family (synthetic ids), and the
  class mean, the unweighted mean over classes: Δ̄ = mean_c Δ_c with standard error
  sqrt(Σ_c s_c² / n_c) / C (the classes' scenarios are disjoint; a class with fewer than 2
  scenarios has no s_c and is left out of the class mean, its SNE and random columns too).

Values are in percent, differences in percentage points, intervals 95 % (normal over scenarios for
differences and losses, pipeline/util/stats.py). The functions here work on tables already read;
pipeline/report.py finds and reads the runs.
"""

from __future__ import annotations

import math
import re
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.episodes.tables import estimate, table_protocol
from pipeline.util.input_error import InputError
from pipeline.util.scenario_ids import family_of
from pipeline.util.stats import Z95, PairedDifference, paired_difference
from sim.choices import Protocol
from sim.protocol import primary

SHIFT_COLUMNS = ("shift_dx", "shift_dy", "shift_dyaw")
SUBSET_RUN = re.compile(
    r"^eval-(?P<trainer>ppo|il)-(?P<method>sne|random)-(?P<k>\d+)-s(?P<seed>\d+)-(?P<agents>log|reactive)$"
)
METHODS = ("sne", "random")
CLASS_MEAN = "class mean"
GROUPINGS = ("intention", "family")  # what `class_rows` groups the validation scenarios by


@dataclass(frozen=True)
class PlannerEpisodes:
    """One planner's episodes of one run, one per scenario; `source` names the run in messages."""

    source: str
    planner: str
    protocol: Protocol
    episodes: pa.Table


@dataclass(frozen=True, order=True)
class SubsetKey:
    """What an SNE run and a random run share to be paired: the subset size, the agents, the seed."""

    k: int
    agents: str
    seed: int


# ------------------------------------------------------------------------------------------ episodes


def require_columns(table: pa.Table, source: str, columns: Sequence[str]) -> None:
    """Raise InputError naming the first of `columns` that `table` lacks."""
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise InputError(f"{source}: episodes table without column {missing[0]!r}")


def _one_per_scenario(table: pa.Table, source: str) -> None:
    """Raise InputError when a scenario has several episodes (several settings or dynamics in one run)."""
    counts = Counter(table.column("scenario_id").to_pylist())
    sid, n = counts.most_common(1)[0]
    if n > 1:
        raise InputError(
            f"{source}: {n} episodes of scenario {sid!r} (several settings or dynamics in one run); "
            "give one run directory per setting"
        )


def planner_episodes(table: pa.Table, source: str, planner: str | None) -> PlannerEpisodes:
    """The episodes of `planner` in an episodes table (None: the table's only planner), checked to hold
    one protocol, its primary metric and one episode per scenario."""
    require_columns(table, source, ("planner", "scenario_id"))
    names = list(dict.fromkeys(table.column("planner").to_pylist()))
    if not names:
        raise InputError(f"{source}: no episodes")
    if planner is None and len(names) > 1:
        raise InputError(f"{source}: holds planners {', '.join(names)}; name one as RUN#PLANNER")
    if planner is not None and planner not in names:
        raise InputError(f"{source}: no episodes of planner {planner!r} (it holds {', '.join(names)})")
    chosen = table if planner is None else table.filter(pc.equal(table.column("planner"), planner))
    protocol = table_protocol(chosen, source)
    require_columns(chosen, source, (primary(protocol).column,))
    _one_per_scenario(chosen, source)
    return PlannerEpisodes(source, planner or names[0], protocol, chosen)


def one_protocol(runs: Sequence[PlannerEpisodes]) -> Protocol:
    """The protocol every run was evaluated with (InputError when two differ)."""
    first = runs[0]
    for run in runs[1:]:
        if run.protocol is not first.protocol:
            raise InputError(
                f"{run.source}: evaluated with protocol {run.protocol}, {first.source} with {first.protocol}; runs "
                "of different protocols cannot be compared (re-evaluate one with `ecd eval --protocol ...`)"
            )
    return first.protocol


def shared_scenarios(runs: Sequence[PlannerEpisodes]) -> list[str]:
    """The scenario ids every run holds, sorted (InputError when there is none)."""
    ids = set.intersection(*(set(r.episodes.column("scenario_id").to_pylist()) for r in runs))
    if not ids:
        raise InputError(f"{', '.join(r.source for r in runs)}: no scenario in common; nothing to pair")
    return sorted(ids)


def primary_fractions(run: PlannerEpisodes, ids: Sequence[str]) -> np.ndarray:
    """The run's primary metric per episode of the scenarios `ids`, in that order, as fractions in [0, 1]."""
    column = run.episodes.column(primary(run.protocol).column).to_numpy(zero_copy_only=False)
    row = {sid: i for i, sid in enumerate(run.episodes.column("scenario_id").to_pylist())}
    return column.astype(np.float64)[[row[sid] for sid in ids]]


def _shifts(run: PlannerEpisodes) -> dict[str, tuple[float, ...]]:
    """Scenario id -> the (dx [m], dy [m], dyaw [rad]) shift its episode faced."""
    require_columns(run.episodes, run.source, SHIFT_COLUMNS)
    columns = [run.episodes.column(c).to_pylist() for c in ("scenario_id", *SHIFT_COLUMNS)]
    return {sid: tuple(shift) for sid, *shift in zip(*columns, strict=True)}


def check_same_shifts(runs: Sequence[PlannerEpisodes], ids: Sequence[str], which: str) -> None:
    """Raise InputError when a run faced another shift than the first run on one of the scenarios `ids`."""
    first = _shifts(runs[0])
    for run in runs[1:]:
        shifts = _shifts(run)
        differ = next((sid for sid in ids if shifts[sid] != first[sid]), None)
        if differ is not None:
            raise InputError(
                f"{run.source} and {runs[0].source}: the {which} runs faced different shifts (scenario {differ!r}); "
                "their episodes cannot be paired"
            )


def _interval_fields(name: str, d: PairedDifference | None) -> dict[str, object]:
    """NAME, NAME_low, NAME_high, NAME_significant of a paired difference (all None for None)."""
    if d is None:
        return dict.fromkeys((name, f"{name}_low", f"{name}_high", f"{name}_significant"))
    return {name: d.diff, f"{name}_low": d.low, f"{name}_high": d.high, f"{name}_significant": d.significant}


def _signed(row: dict, name: str) -> str:
    """A difference with its interval, '+2.00 [+0.50, +3.50]', and ' n.s.' where it is not significant."""
    mark = "" if row[f"{name}_significant"] else " n.s."
    return f"{row[name]:+.2f} [{row[f'{name}_low']:+.2f}, {row[f'{name}_high']:+.2f}]{mark}"


# ---------------------------------------------------------------------------------------- robustness


def _robustness_row(
    unshifted: PlannerEpisodes, shifted: PlannerEpisodes, ids: Sequence[str], baseline_loss: np.ndarray | None
) -> dict[str, object]:
    """One planner's row: its mean primary metric unshifted and shifted [%], its loss and, unless it is the
    baseline (baseline_loss None), the paired difference of its losses to the baseline's [percentage points]."""
    before, after = (100 * primary_fractions(r, ids) for r in (unshifted, shifted))
    loss = paired_difference(before, after)
    to_baseline = None if baseline_loss is None else paired_difference(before - after, baseline_loss)
    return {
        "planner": unshifted.planner, "unshifted_run": unshifted.source, "shifted_run": shifted.source,
        "protocol": str(unshifted.protocol), "metric": primary(unshifted.protocol).name, "scenarios": len(ids),
        "unshifted": float(before.mean()), "shifted": float(after.mean()),
        "loss": loss.diff, "loss_low": loss.low, "loss_high": loss.high,
        "baseline": baseline_loss is None,
    } | _interval_fields("dloss", to_baseline)  # fmt: skip


def robustness_rows(pairs: Sequence[tuple[PlannerEpisodes, PlannerEpisodes]]) -> list[dict]:
    """One row per (unshifted, shifted) pair of one planner's runs, the first pair the baseline, over the
    scenarios every run holds (module docstring)."""
    runs = [run for pair in pairs for run in pair]
    one_protocol(runs)
    for unshifted, shifted in pairs:
        if unshifted.planner != shifted.planner:
            raise InputError(
                f"{unshifted.source} holds planner {unshifted.planner!r}, {shifted.source} {shifted.planner!r}: "
                "a pair is one planner's unshifted and shifted runs"
            )
    ids = shared_scenarios(runs)
    check_same_shifts([u for u, _ in pairs], ids, "unshifted")
    check_same_shifts([s for _, s in pairs], ids, "shifted")
    first = pairs[0]
    baseline_loss = 100 * (primary_fractions(first[0], ids) - primary_fractions(first[1], ids))
    return [_robustness_row(u, s, ids, None if k == 0 else baseline_loss) for k, (u, s) in enumerate(pairs)]


def robustness_markdown(rows: list[dict]) -> str:
    """The robustness table: a sentence saying what it shows, then one line per planner."""
    metric, scenarios = rows[0]["metric"], rows[0]["scenarios"]
    lines = [f"Loss of {metric} from the unshifted to the shifted setting, per scenario ({scenarios} scenarios, "
             f"the same shifts for every planner); percentage points, 95 % intervals.", "",
             f"| planner | {metric} unshifted | {metric} shifted | loss | loss − baseline's loss |",
             "|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        loss = f"{r['loss']:.2f} [{r['loss_low']:.2f}, {r['loss_high']:.2f}]"
        diff = "baseline" if r["baseline"] else _signed(r, "dloss")
        lines.append(f"| {r['planner']} | {r['unshifted']:.2f} | {r['shifted']:.2f} | {loss} | {diff} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------- sne-vs-random


def subset_run(name: str, trainer: str) -> tuple[SubsetKey, str] | None:
    """(K, agents, seed) and method ("sne" or "random") of a run folder eval-TRAINER-METHOD-K-sSEED-AGENTS of
    `trainer`; None for any other name."""
    m = SUBSET_RUN.match(name)
    if m is None or m["trainer"] != trainer:
        return None
    return SubsetKey(int(m["k"]), m["agents"], int(m["seed"])), m["method"]


def _subset_row(identity: dict, sne: np.ndarray, random: np.ndarray, protocol: Protocol) -> dict:
    """A row of both methods' per-scenario primary metric (fractions, paired by position) after `identity`
    (k, agents, seed, seeds): their means [%], with Wilson intervals for one seed (None for a mean over
    seeds), and the paired difference SNE − random [percentage points]."""
    metric = primary(protocol)
    single = identity["seeds"] == 1
    row = identity | {"protocol": str(protocol), "metric": metric.name, "scenarios": int(sne.size)}
    for method, values in zip(METHODS, (sne, random), strict=True):
        e = estimate(metric, values)
        low, high = (e.low, e.high) if single else (None, None)
        row |= {method: e.value, f"{method}_low": low, f"{method}_high": high}
    return row | _interval_fields("diff", paired_difference(100 * sne, 100 * random))


def _seed_means(pairs: list[dict[str, PlannerEpisodes]]) -> tuple[np.ndarray, np.ndarray]:
    """Per scenario every seed holds (sorted): the mean over seeds of SNE's and of random's primary metric."""
    ids = shared_scenarios([run for pair in pairs for run in pair.values()])
    sne, random = (np.mean([primary_fractions(p[m], ids) for p in pairs], axis=0) for m in METHODS)
    return sne, random


def subset_rows(runs: dict[SubsetKey, dict[str, PlannerEpisodes]]) -> list[dict]:
    """One row per (K, agents, seed) holding both an SNE and a random run, sorted, then one per (K, agents)
    with two such seeds or more: the mean over seeds (module docstring). Incomplete pairs are left out."""
    protocol = one_protocol([run for methods in runs.values() for run in methods.values()])
    complete = {key: methods for key, methods in sorted(runs.items()) if set(methods) == set(METHODS)}
    rows, by_setting = [], defaultdict(list)
    for key, methods in complete.items():
        ids = shared_scenarios(list(methods.values()))
        sne, random = (primary_fractions(methods[m], ids) for m in METHODS)
        identity = {"k": key.k, "agents": key.agents, "seed": key.seed, "seeds": 1}
        rows.append(_subset_row(identity, sne, random, protocol))
        by_setting[(key.k, key.agents)].append(methods)
    for (k, agents), pairs in sorted(by_setting.items()):
        if len(pairs) >= 2:
            identity = {"k": k, "agents": agents, "seed": None, "seeds": len(pairs)}
            rows.append(_subset_row(identity, *_seed_means(pairs), protocol))
    return rows


def subset_markdown(trainer: str, protocol: Protocol, rows: list[dict]) -> str:
    """The SNE-against-random table of one trainer's runs: a sentence, then one line per row."""
    metric = primary(protocol).name
    lines = [f"{trainer.upper()} on SNE-sampled against random subsets: {metric} [%], 95 % intervals; "
             "Δ = SNE − random, paired over the same validation scenarios.", "",
             f"| K | agents | seed | SNE {metric} | random {metric} | Δ SNE − random |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        if r["seeds"] == 1:
            seed = str(r["seed"])
            cells = [f"{r[m]:.2f} [{r[f'{m}_low']:.2f}, {r[f'{m}_high']:.2f}]" for m in METHODS]
        else:
            seed, cells = f"mean of {r['seeds']}", [f"{r[m]:.2f}" for m in METHODS]
        lines.append(f"| {r['k']} | {r['agents']} | {seed} | {cells[0]} | {cells[1]} | {_signed(r, 'diff')} |")
    if not rows:
        lines += ["", "No (K, agents, seed) has both an SNE and a random run yet."]
    return "\n".join(lines) + "\n"


def _groups(run: PlannerEpisodes, ids: Sequence[str], by: str) -> list[str | None]:
    """The class of each scenario of `ids` under grouping `by` (None: unknown, e.g. the family of a WOMD id)."""
    if by == "family":
        return [family_of(sid) for sid in ids]
    require_columns(run.episodes, run.source, ("intention",))
    label = dict(zip(run.episodes.column("scenario_id").to_pylist(), run.episodes.column("intention").to_pylist(),
                     strict=True))  # fmt: skip
    return [label[sid] for sid in ids]


def class_mean_difference(per_class: Sequence[np.ndarray], z: float = Z95) -> PairedDifference:
    """The unweighted mean over classes of the per-class mean paired difference (each class's
    differences one array), with its interval (module docstring); n is the number of classes that
    enter it, those of 2 scenarios or more."""
    usable = [d for d in per_class if d.size >= 2]
    if not usable:
        return PairedDifference(math.nan, math.nan, math.nan, 0)
    mean = float(np.mean([d.mean() for d in usable]))
    half = z * math.sqrt(sum(d.var(ddof=1) / d.size for d in usable)) / len(usable)
    return PairedDifference(mean, mean - half, mean + half, len(usable))


def class_rows(runs: dict[SubsetKey, dict[str, PlannerEpisodes]]) -> list[dict]:
    """Per (K, agents) with complete pairs, over all its seeds (the per-scenario mean where there are several):
    one row per intention class and per family, then each grouping's class mean (module docstring)."""
    complete = {key: methods for key, methods in sorted(runs.items()) if set(methods) == set(METHODS)}
    by_setting = defaultdict(list)
    for key, methods in complete.items():
        by_setting[(key.k, key.agents)].append(methods)
    rows = []
    for (k, agents), pairs in sorted(by_setting.items()):
        every = [run for pair in pairs for run in pair.values()]
        ids = shared_scenarios(every)
        sne, random = (100 * np.mean([primary_fractions(p[m], ids) for p in pairs], axis=0) for m in METHODS)
        identity = {"k": k, "agents": agents, "seeds": len(pairs), "metric": primary(every[0].protocol).name}
        for by in GROUPINGS:
            labels = np.array(_groups(every[0], ids, by), dtype=object)
            masks = {c: labels == c for c in sorted({c for c in labels if c is not None})}  # class -> its scenarios
            for c, inside in masks.items():
                rows.append(identity | {"by": by, "class": c, "scenarios": int(inside.sum()),
                                        "sne": float(sne[inside].mean()), "random": float(random[inside].mean())}
                            | _interval_fields("diff", paired_difference(sne[inside], random[inside])))  # fmt: skip
            if not masks:
                continue
            usable = [m for m in masks.values() if m.sum() >= 2]  # the classes the class mean averages
            means = {m: float(np.mean([v[u].mean() for u in usable])) if usable else math.nan
                     for m, v in zip(METHODS, (sne, random), strict=True)}  # fmt: skip
            mean = class_mean_difference([(sne - random)[m] for m in masks.values()])
            rows.append(identity | {"by": by, "class": CLASS_MEAN, "scenarios": int(sum(u.sum() for u in usable))}
                        | means | _interval_fields("diff", mean))  # fmt: skip
    return rows


def class_markdown(trainer: str, rows: list[dict]) -> str:
    """The by-class table: a sentence, then one line per (K, agents, grouping, class)."""
    if not rows:
        return ""
    metric = rows[0]["metric"]
    lines = [f"{trainer.upper()} on SNE-sampled against random subsets, by intention class and network family: "
             f"{metric} [%] (the mean over seeds per scenario), Δ = SNE − random paired within the class, 95 % "
             f"intervals; `{CLASS_MEAN}` is the unweighted mean over the classes of 2 scenarios or more.", "",
             "| K | agents | seeds | by | class | scenarios | SNE | random | Δ SNE − random |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        diff = _signed(r, "diff") if r["diff_low"] is not None and not math.isnan(r["diff_low"]) else "n/a"
        lines.append(f"| {r['k']} | {r['agents']} | {r['seeds']} | {r['by']} | {r['class']} | {r['scenarios']} | "
                     f"{r['sne']:.2f} | {r['random']:.2f} | {diff} |")  # fmt: skip
    return "\n".join(lines) + "\n"
