"""Failure tables over `ecd eval` episodes (`ecd report --mode failures`, docs/evaluation.md "The failure report").

Each episode gets its *first failure kind* (`first_failures`), from its flags and the simulator steps t
of their first occurrence (11..90 under the full-episode protocol; -1 = never):

- "offroad" when it left the road and did not overlap an object before (first_offroad <=
  first_collision, or no collision at all: a step with both counts as offroad);
- "collision" when it overlapped an object first;
- either with " after arrival" when the episode had arrived before it (arrival_step >= 0 and the
  failure's step > arrival_step): under the full-episode protocol an episode runs on after arriving,
  and a failure then still costs it its AR[95:75] (no offroad and no overlap in the whole episode);
- "low progress" when it neither left the road nor collided and did not arrive (`arrived` False);
- "ok" otherwise.

A row group is one planner's episodes of one setting (agents + shift) of one run; `label` names it in
the tables: the planner, with its dynamics where the runs hold it with several, and its run where the
name still repeats within a setting. Percentages throughout, differences in percentage points, 95 %
intervals (pipeline/util/stats.py). The tables (polars, no per-episode Python):

- `class_rows`: per row group and intention class (or network family of a synthetic id, "other" for
  WOMD ids), `all` first: episodes, the protocol's primary metric (AR[95:75], the `ar_mean` column,
  under full-episode), OR and CR, and the share of each first-failure kind;
- `paired_rows`: per intention, the primary metric's paired difference of each row group to the
  setting's baseline over the scenarios both hold, shifts checked equal as `ecd report` compares;
- `reference_passes`: the scenarios that every non-reference planner of a setting fails (kind not
  "ok") and the reference planner passes, with each planner's first failure;
- `frame_picks`: per learned planner, the first episode of each (intention, kind) failure class, the
  largest classes first, at most N (the frames pipeline/viz/failure_frames.py draws).

pipeline/report.py reads and checks the runs (protocol, roadgraph capacity) and writes the report.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Sequence

import numpy as np
import polars as pl
import pyarrow as pa

from pipeline.util.document import Block
from pipeline.util.input_error import InputError
from pipeline.util.scenario_ids import FAMILY_PATTERN
from pipeline.util.stats import paired_difference
from sim.protocol import Metric

OFFROAD, COLLISION, LOW_PROGRESS, OK = "offroad", "collision", "low progress", "ok"
AFTER_ARRIVAL = " after arrival"
KINDS = (OFFROAD, COLLISION, OFFROAD + AFTER_ARRIVAL, COLLISION + AFTER_ARRIVAL, LOW_PROGRESS, OK)
NEVER = -1  # the step of what did not happen
ALL, OTHER_FAMILY = "all", "other"
# sim/planners.py's built-in REFERENCE_PLANNERS by name, without torch (tests/test_failures_report.py checks)
REFERENCE_PLANNERS = ("expert", "constant-velocity", "idm")
DEFAULT_REFERENCE = "idm"
GROUP = ("run", "planner", "dynamics", "agents", "setting")  # what one row group shares
SETTING = ("agents", "setting")
IDENTITY = ("order", "label", "run", "planner", "dynamics", "agents", "setting")  # a row group (order: as given)
SHIFT_COLUMNS = ("shift_dx", "shift_dy", "shift_dyaw")
NEEDED = ("scenario_id", "intention", "planner", "dynamics", "agents", "setting", "arrived", "offroad", "collision",
          "arrival_step", "first_offroad", "first_collision")  # fmt: skip


# ------------------------------------------------------------------------------------------ episodes


def first_failures(episodes: pl.DataFrame) -> pl.DataFrame:
    """The episodes with `failure` (the first failure kind, module docstring), `failure_step` (its step t,
    NEVER for low progress and ok) and `family` (of a synthetic scenario id; "other" for any other id)."""
    off = pl.when(pl.col("offroad")).then(pl.col("first_offroad"))  # null where it never left the road
    hit = pl.when(pl.col("collision")).then(pl.col("first_collision"))
    step = pl.min_horizontal(off, hit)
    kind = (
        pl.when(off.is_not_null() & (hit.is_null() | (off <= hit))).then(pl.lit(OFFROAD))
        .when(hit.is_not_null()).then(pl.lit(COLLISION))
        .when(~pl.col("arrived")).then(pl.lit(LOW_PROGRESS))
        .otherwise(pl.lit(OK))
    )  # fmt: skip
    after = step.is_not_null() & (pl.col("arrival_step") >= 0) & (step > pl.col("arrival_step"))
    return episodes.with_columns(
        failure=pl.when(after).then(pl.concat_str([kind, pl.lit(AFTER_ARRIVAL)])).otherwise(kind),
        failure_step=step.fill_null(NEVER).cast(pl.Int64),
        family=pl.col("scenario_id").str.extract(FAMILY_PATTERN, 1).fill_null(OTHER_FAMILY),
    )


def _labels(groups: list[dict]) -> list[str]:
    """The label of each row group (module docstring)."""
    dynamics = defaultdict(set)
    for g in groups:
        dynamics[g["planner"]].add(g["dynamics"])
    names = [g["planner"] if len(dynamics[g["planner"]]) == 1 else f"{g['planner']}-{g['dynamics']}" for g in groups]
    repeats = Counter((name, g["agents"], g["setting"]) for name, g in zip(names, groups, strict=True))
    return [name if repeats[(name, g["agents"], g["setting"])] == 1 else f"{name} ({g['run']})"
            for name, g in zip(names, groups, strict=True)]  # fmt: skip


def episode_frame(parts: Sequence[tuple[str, pa.Table]]) -> pl.DataFrame:
    """All episodes of (source, episodes table) parts in one frame, in the order given, with `run` (the
    source), `row` (the episode's index), `order` (its row group's index), `label` and the columns
    `first_failures` adds. InputError when a table lacks a column or a row group holds a scenario twice."""
    frames = []
    for source, table in parts:
        missing = [c for c in NEEDED if c not in table.column_names]
        if missing:
            raise InputError(f"{source}: episodes table without column {missing[0]!r}")
        frames.append(pl.from_arrow(table).with_columns(run=pl.lit(str(source))))
    if not frames or not sum(f.height for f in frames):
        raise InputError("no episodes in the given run directories")
    df = pl.concat(frames, how="diagonal_relaxed").with_row_index("row")
    groups = df.select(GROUP).unique(maintain_order=True)
    groups = groups.with_columns(order=pl.int_range(pl.len()), label=pl.Series(_labels(groups.to_dicts())))
    df = df.join(groups, on=list(GROUP), how="left").sort("row")
    twice = df.group_by([*GROUP, "scenario_id"], maintain_order=True).len().filter(pl.col("len") > 1)
    if twice.height:
        r = twice.row(0, named=True)
        raise InputError(f"{r['run']}: {r['len']} episodes of scenario {r['scenario_id']!r} for planner "
                         f"{r['planner']!r} in setting {r['setting']}; give one run directory per setting")  # fmt: skip
    return first_failures(df)


def row_groups(df: pl.DataFrame) -> pl.DataFrame:
    """One row per row group (IDENTITY columns), in the order given."""
    return df.select(IDENTITY).unique().sort("order")


def find_groups(df: pl.DataFrame, name: str, option: str) -> pl.DataFrame:
    """The row groups a planner name given as `option` names: its label, planner, planner-dynamics or, for
    a checkpoint's POLICY-DYNAMICS:RUN, its RUN. InputError naming the runs' planners when none matches."""
    groups = row_groups(df)
    planner = pl.col("planner")
    hit = groups.filter((pl.col("label") == name) | (planner == name)
                        | (pl.concat_str([planner, pl.lit("-"), pl.col("dynamics")]) == name)
                        | (planner.str.split(":").list.last() == name))  # fmt: skip
    if hit.is_empty():
        runs = ", ".join(dict.fromkeys(df["run"].to_list()))
        held = ", ".join(dict.fromkeys(groups["label"].to_list()))
        raise InputError(f"{option} {name!r} matches no planner of {runs} (they hold: {held})")
    return hit


# ------------------------------------------------------------------------------------------ by class


def class_rows(df: pl.DataFrame, by: str, metric: Metric) -> list[dict]:
    """Per row group and class of `by` ("intention" or "family"; `all` first, then the classes in name order):
    episodes, `metric` (the protocol's primary), OR, CR and the share of each first-failure kind, in %."""
    aggs = [
        pl.len().alias("episodes"),
        (100 * pl.col(metric.column).cast(pl.Float64).mean()).alias(metric.name),
        (100 * pl.col("offroad").cast(pl.Float64).mean()).alias("OR"),
        (100 * pl.col("collision").cast(pl.Float64).mean()).alias("CR"),
        *[(100 * (pl.col("failure") == k).cast(pl.Float64).mean()).alias(k) for k in KINDS],
    ]
    every = df.group_by(IDENTITY).agg(aggs).with_columns(**{"class": pl.lit(ALL)})
    per = df.group_by([*IDENTITY, by]).agg(aggs).rename({by: "class"})
    rows = pl.concat([every, per.select(every.columns)]).with_columns(by=pl.lit(by), each=pl.col("class") != ALL)
    rows = rows.sort("order", "each", "class").drop("order", "each", "planner").rename({"label": "planner"})
    return rows.select("planner", "dynamics", "agents", "setting", "by", "class", pl.exclude(
        "planner", "dynamics", "agents", "setting", "by", "class")).to_dicts()  # fmt: skip


def class_block(rows: list[dict], metric: Metric) -> Block:
    """The table of `class_rows`: percentages to one decimal."""
    head = ("planner", "setting", rows[0]["by"] if rows else "class", "episodes", f"{metric.name} [%]", "OR [%]",
            "CR [%]", *(f"{k} [%]" for k in KINDS))  # fmt: skip
    body = [(r["planner"], r["setting"], r["class"], str(r["episodes"]),
             *(f"{r[c]:.1f}" for c in (metric.name, "OR", "CR", *KINDS))) for r in rows]  # fmt: skip
    return Block("table", rows=(head, *body))


# ---------------------------------------------------------------------------------------------- paired


def _check_shifts(joined: pl.DataFrame, base: dict, other: dict) -> None:
    """Refuse pairs of episodes that faced different shifts (where both tables record them)."""
    for c in SHIFT_COLUMNS:
        if c in joined.columns and f"{c}_other" in joined.columns:
            a, b = pl.col(c), pl.col(f"{c}_other")
            if joined.select((a.is_not_null() & b.is_not_null() & (a != b)).any()).item():
                raise InputError(f"{other['run']}: {other['label']} and {base['label']} ({base['setting']}) faced "
                                 "different shifts; their episodes cannot be paired")  # fmt: skip


def _pair(df: pl.DataFrame, base: dict, other: dict, metric: Metric) -> list[dict]:
    """The rows of one row group against its setting's baseline: all paired episodes, then each intention."""
    cols = ["scenario_id", "intention", metric.column, *(c for c in SHIFT_COLUMNS if c in df.columns)]
    a = df.filter(pl.col("order") == base["order"]).select(cols)
    b = df.filter(pl.col("order") == other["order"]).select([c for c in cols if c != "intention"])
    joined = a.join(b, on="scenario_id", how="inner", suffix="_other").sort("scenario_id")
    _check_shifts(joined, base, other)
    va = 100 * joined[metric.column].cast(pl.Float64).to_numpy()
    vb = 100 * joined[f"{metric.column}_other"].cast(pl.Float64).to_numpy()
    classes = joined["intention"].to_numpy()
    rows = []
    for label in [ALL, *sorted(set(classes.tolist()))]:
        keep = np.ones(classes.size, bool) if label == ALL else classes == label
        d = paired_difference(vb[keep], va[keep])
        rows.append({"planner": other["label"], "baseline": base["label"], "agents": other["agents"],
                     "setting": other["setting"], "intention": label, "paired": d.n, "metric": metric.name,
                     "baseline_value": float(va[keep].mean()) if d.n else math.nan,
                     "value": float(vb[keep].mean()) if d.n else math.nan,
                     "diff": d.diff, "diff_low": d.low, "diff_high": d.high, "significant": d.significant})  # fmt: skip
    return rows


def paired_rows(df: pl.DataFrame, metric: Metric, baseline: str | None = None) -> tuple[list[dict], list[str]]:
    """Per setting, every row group against the setting's baseline (`baseline`, matched as `find_groups`
    does; default the first row group given, or the setting's first where that planner is not in it), per
    intention (`all` first): the paired difference of `metric` [percentage points]. Also notes, one line
    per setting without the baseline asked for (left out)."""
    groups = row_groups(df)
    named = find_groups(df, baseline, "--baseline") if baseline is not None else groups.head(1)
    wanted = set(named["label"].to_list())
    rows, notes = [], []
    for (agents, setting), members in groups.group_by(SETTING, maintain_order=True):
        members = members.to_dicts()
        base = next((g for g in members if g["label"] in wanted), None)
        if base is None and baseline is not None:
            notes.append(f"Setting {agents}/{setting} holds no {baseline!r}: left out of the paired table.")
            continue
        base = base or members[0]
        rows += [r for g in members if g is not base for r in _pair(df, base, g, metric)]
    return rows, notes


def _signed(r: dict) -> str:
    if r["paired"] == 0:
        return "no shared episodes"
    if r["paired"] < 2:
        return f"{r['diff']:+.1f} (1 episode)"
    mark = "" if r["significant"] else " n.s."
    return f"{r['diff']:+.1f} [{r['diff_low']:+.1f}, {r['diff_high']:+.1f}]{mark}"


def paired_block(rows: list[dict]) -> Block:
    """The table of `paired_rows`."""
    metric = rows[0]["metric"] if rows else "AR"
    head = ("planner", "baseline", "setting", "intention", "paired", f"{metric} [%]", "baseline's [%]",
            f"Δ{metric} [pp]")  # fmt: skip
    body = [(r["planner"], r["baseline"], r["setting"], r["intention"], str(r["paired"]),
             *(f"{r[c]:.1f}" if r["paired"] else "—" for c in ("value", "baseline_value")), _signed(r))
            for r in rows]  # fmt: skip
    return Block("table", rows=(head, *body))


# ------------------------------------------------------------------------------------------ reference


def reference_groups(df: pl.DataFrame, reference: str | None) -> pl.DataFrame:
    """The reference row groups (one per setting at most): those `reference` names (`find_groups`), by default
    those of planner DEFAULT_REFERENCE (none when the runs hold no such planner)."""
    if reference is not None:
        found = find_groups(df, reference, "--reference")
    else:
        found = row_groups(df).filter(pl.col("planner") == DEFAULT_REFERENCE)
    return found.sort("order").unique(SETTING, keep="first", maintain_order=True)


def reference_passes(df: pl.DataFrame, references: pl.DataFrame) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(failed, counts): `failed` the episodes of the non-reference row groups of each setting with a reference
    on the scenarios that all of them fail (kind not "ok") and the setting's reference passes ("ok"), in
    the order given; `counts` per setting (agents, setting, reference, planners, shared: the scenarios
    that the reference and every one of those planners hold, listed: how many of them are in `failed`)."""
    refs = references.select(*SETTING, pl.col("order").alias("ref_order"), pl.col("label").alias("reference"))
    learned = (df.filter(~pl.col("planner").is_in(REFERENCE_PLANNERS))
               .join(refs, on=list(SETTING), how="inner").filter(pl.col("order") != pl.col("ref_order")))  # fmt: skip
    ref = df.join(refs, left_on=["order"], right_on=["ref_order"], how="semi")
    ref = ref.select(*SETTING, "scenario_id", passed=pl.col("failure") == OK)
    n = learned.group_by(SETTING).agg(planners=pl.col("order").n_unique())
    per = learned.group_by([*SETTING, "scenario_id"]).agg(held=pl.col("order").n_unique(),
                                                          failed=(pl.col("failure") != OK).sum())  # fmt: skip
    shared = per.join(n, on=list(SETTING)).filter(pl.col("held") == pl.col("planners"))
    shared = shared.join(ref, on=[*SETTING, "scenario_id"], how="inner")
    keep = shared.filter((pl.col("failed") == pl.col("planners")) & pl.col("passed"))
    failed = learned.join(keep.select(*SETTING, "scenario_id"), on=[*SETTING, "scenario_id"], how="semi")
    counts = shared.group_by(SETTING).agg(shared=pl.len(), listed=((pl.col("failed") == pl.col("planners"))
                                                                   & pl.col("passed")).sum())  # fmt: skip
    counts = refs.join(n, on=list(SETTING), how="inner").join(counts, on=list(SETTING), how="left")
    counts = counts.with_columns(pl.col("shared", "listed").fill_null(0)).sort("ref_order")
    return failed.sort("row"), counts


def _at(kind: str, step: int) -> str:
    return kind if step == NEVER else f"{kind} @ t={step}"


def reference_blocks(failed: pl.DataFrame, counts: pl.DataFrame) -> list[Block]:
    """A sentence and a table per setting with a reference: scenario, intention, family, then each learned
    planner's first failure kind and its step."""
    if counts.is_empty():
        return [Block("p", "No non-reference planner was evaluated in a setting of the reference.")]
    blocks = []
    for c in counts.to_dicts():
        mine = failed.filter((pl.col("agents") == c["agents"]) & (pl.col("setting") == c["setting"]))
        labels = list(dict.fromkeys(mine.sort("order")["label"].to_list()))
        n, ref = c["planners"], c["reference"]
        who = f"all {n} non-reference planners" if n > 1 else "the non-reference planner"
        blocks.append(Block("p", f"Setting {c['agents']}/{c['setting']}: {c['listed']} of the {c['shared']} scenarios "
                                 f"that {ref} and {who} hold are failed by {'every one of them' if n > 1 else 'it'} "
                                 f"and passed by {ref}."))  # fmt: skip
        if mine.is_empty():
            continue
        cells = mine.with_columns(cell=pl.struct("failure", "failure_step"))
        wide = cells.pivot(on="label", index=["scenario_id", "intention", "family"], values="cell")
        body = []
        for r in wide.sort("scenario_id").to_dicts():  # the listed scenarios, for display
            body.append((r["scenario_id"], r["intention"], r["family"],
                         *(_at(r[lb]["failure"], r[lb]["failure_step"]) for lb in labels)))  # fmt: skip
        blocks.append(Block("table", rows=(("scenario", "intention", "family", *labels), *body)))
    return blocks


# ---------------------------------------------------------------------------------------------- frames


def frame_picks(df: pl.DataFrame, per_planner: int) -> pl.DataFrame:
    """Per learned (non-reference) row group, the first episode (in table order) of each (intention, kind)
    class of failed episodes (kind not "ok"), with `size` (its class's episodes): the largest classes
    first (ties by intention and kind), at most `per_planner` (0: none)."""
    fails = df.filter(~pl.col("planner").is_in(REFERENCE_PLANNERS) & (pl.col("failure") != OK))
    classes = fails.group_by("order", "intention", "failure").agg(size=pl.len(), row=pl.col("row").min())
    ranked = classes.sort(["order", "size", "intention", "failure"], descending=[False, True, False, False])
    ranked = ranked.with_columns(rank=pl.int_range(pl.len()).over("order")).filter(pl.col("rank") < per_planner)
    return df.join(ranked.select("row", "size", "rank"), on="row", how="inner").sort("order", "rank")
