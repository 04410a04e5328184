"""`ecd report`: one comparison table from several evaluation runs, with paired differences.

Rows are (planner, dynamics, agents, shift setting) groups of episodes from the given `ecd eval`
output directories. Within each setting (agents + shift), the baseline row (the first given, or
`--baseline`) is compared with every other row on the episodes both share: same scenario id,
and the same applied shift (checked: shifts are a function of scenario, seed and setting only, so
a mismatch means the runs are not comparable and is reported as an error). Differences are
means of per-episode differences with 95 % intervals (pipeline/util/stats.py); "n.s." marks those
whose interval contains 0. All runs must share one evaluation protocol (sim/protocol.py): the
metrics, and what an episode is, differ between them; tables written before protocols existed
are end-at-arrival.

All runs must also come from stores of one roadgraph capacity (the R points per scenario: 20,000
for WOMD v1.0-v1.1, 30,000 for v1.2+, None when it varies per scenario as in generated data), read
from each run's config.json ("store_dataset", the evaluated split's dataset record of the store
manifest): the roadgraph that offroad and the observations see differs between capacities. A run
whose capacity is not known — config.json without "store_dataset" (evaluated before ecd recorded
it), or null there (a store made before ingest recorded it) — counts as capacity "unknown", a
value of its own: runs compare when every run's capacity is the same value (all unknown, as before
this check, included) and are refused, in one line naming both directories and both capacities,
when any two differ (unknown against a known capacity included). Re-running the same `ecd eval`
into an older run's directory records it (every finished run is kept); a store without the
record must be re-ingested.

Two more paired tables (`--mode`, pipeline/episodes/paired.py), under the same capacity and protocol
checks: `robustness`, each planner's loss of the primary metric from an unshifted to a shifted run
(the arguments RUN or RUN#PLANNER in (unshifted, shifted) pairs, the first pair the baseline), and
`sne-vs-random`, SNE-sampled against random subsets paired per (K, agents, seed) and over seeds (the
one argument a directory of eval-{trainer}-{sne,random}-{K}-s{seed}-{agents} runs), followed by the
same per intention class and network family with the class mean. `--out F` writes F.md, and F.csv
where the table has rows (sne-vs-random: F-by-class.csv too).

`failures` (pipeline/episodes/failures.py, under the same checks): each episode's first failure kind,
its shares per intention and per network family for every planner, the primary metric paired against
the baseline per intention, the scenarios every learned planner fails and a reference planner
(`--reference`, default idm) passes, and frames of the first failure of each (intention, kind) class
of each learned planner with the observation tokens it saw (at most `--render` per planner, into
F-frames/; pipeline/viz/failure_frames.py); `--out F` writes F.md, F.csv (the per-intention rows) and
F.html (the same with the frames embedded).
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from pipeline.episodes import failures
from pipeline.episodes.paired import (
    PlannerEpisodes,
    SubsetKey,
    class_markdown,
    class_rows,
    one_protocol,
    planner_episodes,
    robustness_markdown,
    robustness_rows,
    subset_markdown,
    subset_rows,
    subset_run,
)
from pipeline.episodes.tables import estimate_fields, interval_note, summarize, table_protocol
from pipeline.util.atomic import atomic_path
from pipeline.util.document import Block, to_html, to_markdown
from pipeline.util.input_error import InputError
from pipeline.util.stage_choices import ReportMode, Trainer
from pipeline.util.stats import paired_difference
from sim.choices import Protocol
from sim.errors import UserError
from sim.protocol import metrics, primary


@dataclass(frozen=True)
class Capacity:
    """The roadgraph capacity of the store a run evaluated (module docstring): `known` False when the run
    does not say; `points` the store's R (None: it varies per scenario), `version` its WOMD version."""

    known: bool
    points: int | None = None
    version: str | None = None
    why: str = ""  # why it is unknown, or the range of a varying capacity

    @property
    def key(self) -> tuple[bool, int | None]:
        """What must be equal for two runs to be compared."""
        return (self.known, self.points)

    def describe(self) -> str:
        if not self.known:
            return f"unknown capacity ({self.why})"
        if self.points is None:
            return f"varying roadgraph points per scenario ({self.why})"
        return f"{self.version} ({self.points} points)" if self.version else f"{self.points} points"


UNKNOWN = Capacity(False, why="not recorded")


def run_capacity(run_dir: Path) -> Capacity:
    """The capacity that `ecd eval` recorded in run_dir/config.json ("store_dataset")."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        return Capacity(False, why="no config.json")
    try:
        config = json.loads(path.read_text())
    except (OSError, ValueError):
        raise InputError(f"{path}: unreadable (not JSON)") from None
    if not isinstance(config, dict) or "store_dataset" not in config:
        return Capacity(False, why="evaluated before ecd recorded it")
    dataset = config["store_dataset"]
    if not isinstance(dataset, dict) or "capacity" not in dataset:
        return Capacity(False, why="the store predates its dataset record")
    points = dataset["capacity"]
    if points is None:
        r = dataset.get("roadgraph_points") or {}
        return Capacity(True, None, None, f"{r.get('min')}-{r.get('max')}")
    return Capacity(True, int(points), dataset.get("womd_version"))


def check_capacities(a_source: str, a: Capacity, b_source: str, b: Capacity) -> None:
    """Refuse to compare runs on stores of different roadgraph capacity (module docstring)."""
    if a.key != b.key:
        hint = (
            "re-run the same `ecd eval` into the older directory to record it, or re-ingest a store that predates it"
            if not (a.known and b.known)
            else "ingest both with one --roadgraph-points"
        )
        raise InputError(
            f"{a_source} and {b_source} evaluated stores of different roadgraph capacity: {a.describe()} vs "
            f"{b.describe()}; their runs cannot be compared ({hint})"
        )


@dataclass
class Group:
    source: str
    planner: str
    dynamics: str
    agents: str
    setting: str
    shift: str
    max_xy: float
    max_yaw_deg: float
    episodes: pa.Table
    protocol: Protocol
    capacity: Capacity = UNKNOWN

    @property
    def name(self) -> str:
        return f"{self.planner}-{self.dynamics}"


def episodes_path(run_dir: Path) -> Path:
    """run_dir/episodes.parquet, checked to exist (InputError: not an `ecd eval` output directory)."""
    path = Path(run_dir) / "episodes.parquet"
    if not path.is_file():
        raise InputError(f"{run_dir}: not an ecd eval output directory (no episodes.parquet)")
    return path


def read_episodes(path: Path) -> pa.Table:
    """The episodes table at `path` (InputError when it cannot be read)."""
    try:
        return pq.read_table(path)
    except Exception as exc:
        raise InputError(f"{path}: unreadable episodes table ({exc})") from None


def check_one_capacity(run_dirs: Sequence[Path]) -> None:
    """Refuse runs on stores of different roadgraph capacity: each is checked against the first."""
    first: tuple[str, Capacity] | None = None
    for d in run_dirs:
        capacity = run_capacity(Path(d))
        first = first or (str(d), capacity)
        check_capacities(*first, str(d), capacity)


def load_groups(run_dirs: list[Path]) -> list[Group]:
    groups: list[Group] = []
    first: tuple[str, Capacity] | None = None
    for d in run_dirs:
        path = episodes_path(d)
        capacity = run_capacity(Path(d))
        if first is None:
            first = (str(d), capacity)
        check_capacities(*first, str(d), capacity)
        table = read_episodes(path)
        keys = ("planner", "dynamics", "agents", "setting")
        protocol = table_protocol(table, path)
        if groups and protocol is not groups[0].protocol:
            raise InputError(
                f"{d}: evaluated with protocol {protocol}, {groups[0].source} with {groups[0].protocol}; runs of "
                "different protocols cannot be compared (re-evaluate one with `ecd eval --protocol ...`)"
            )
        need = (*keys, "scenario_id", *(m.column for m in metrics(protocol)))
        missing = [k for k in need if k not in table.column_names]
        if missing:
            raise InputError(f"{path}: missing column {missing[0]!r}")
        combos = table.select(list(keys)).to_pylist()
        for combo in dict.fromkeys(tuple(c.values()) for c in combos):
            mask = np.ones(table.num_rows, bool)
            for k, v in zip(keys, combo, strict=True):
                mask &= table.column(k).to_numpy(zero_copy_only=False) == v
            part = table.filter(pa.array(mask))
            row = part.slice(0, 1).to_pylist()[0]
            groups.append(
                Group(str(d), *combo, row["shift_mode"], row["max_xy"], row["max_yaw_deg"], part, protocol, capacity)
            )
    if not groups:
        raise InputError("no episodes in the given run directories")
    return groups


def _paired(base: Group, other: Group) -> dict[str, object]:
    check_capacities(base.source, base.capacity, other.source, other.capacity)
    a = {sid: i for i, sid in enumerate(base.episodes.column("scenario_id").to_pylist())}
    b_ids = other.episodes.column("scenario_id").to_pylist()
    pairs = [(a[sid], j) for j, sid in enumerate(b_ids) if sid in a]
    kinds = metrics(base.protocol)
    if not pairs:
        return {m.name: None for m in kinds} | {"paired": 0}
    ia, ib = (np.array(x) for x in zip(*pairs, strict=True))
    for col in ("shift_dx", "shift_dy", "shift_dyaw"):
        if col in base.episodes.column_names and col in other.episodes.column_names:
            sa = base.episodes.column(col).to_numpy()[ia]
            sb = other.episodes.column(col).to_numpy()[ib]
            if not np.array_equal(sa, sb):
                raise InputError(
                    f"{other.source}: {other.name} and {base.name} ({base.setting}) faced different shifts; "
                    "their episodes cannot be paired"
                )
    out: dict[str, object] = {"paired": len(pairs)}
    for m in kinds:
        va = base.episodes.column(m.column).to_numpy().astype(np.float64)[ia] * 100
        vb = other.episodes.column(m.column).to_numpy().astype(np.float64)[ib] * 100
        out[m.name] = paired_difference(vb, va)
    return out


def compare(groups: list[Group], baseline: str | None = None) -> list[dict]:
    """One row per group: estimates, and differences to its setting's baseline group."""
    rows = []
    settings = list(dict.fromkeys((g.agents, g.setting) for g in groups))
    for agents, setting in settings:
        members = [g for g in groups if (g.agents, g.setting) == (agents, setting)]
        if baseline is not None:
            chosen = [g for g in members if baseline in (g.planner, g.name)]
            if not chosen:
                names = ", ".join(sorted({g.name for g in groups}))
                raise InputError(f"--baseline {baseline!r} matches no run (runs: {names})")
            base = chosen[0]
        else:
            base = members[0]
        for g in members:
            est = summarize(g.episodes, g.protocol)
            row = {
                "planner": g.planner, "dynamics": g.dynamics, "agents": g.agents, "shift": g.shift,
                "max_xy": g.max_xy, "max_yaw_deg": g.max_yaw_deg, "episodes": g.episodes.num_rows,
                "baseline": base.name, "protocol": str(g.protocol),
            }  # fmt: skip
            row |= estimate_fields(est, digits=None)
            diffs = None if g is base else _paired(base, g)
            row["paired"] = None if diffs is None else diffs["paired"]
            for m in est:
                d = None if diffs is None else diffs[m]
                row[f"d{m}"] = None if d is None else d.diff
                row[f"d{m}_low"] = None if d is None else d.low
                row[f"d{m}_high"] = None if d is None else d.high
                row[f"d{m}_significant"] = None if d is None else d.significant
            rows.append(row)
    return rows


def _diff(row: dict, m: str) -> str:
    if row[f"d{m}"] is None:
        return "—" if row["paired"] is None else "no shared episodes"
    mark = "" if row[f"d{m}_significant"] else " n.s."
    return f"{row[f'd{m}']:+.2f} [{row[f'd{m}_low']:+.2f}, {row[f'd{m}_high']:+.2f}]{mark}"


def markdown(rows: list[dict]) -> str:
    protocol = Protocol.parse(rows[0]["protocol"])
    names = [m.name for m in metrics(protocol)]
    head = ["planner", "dynamics", "agents", "shift", "xy [m]", "yaw [deg]", "episodes"]
    head += [f"{m} [%]" for m in names] + [f"Δ{m} vs baseline" for m in names]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        est = [f"{r[m]:.2f} [{r[m + '_low']:.2f}, {r[m + '_high']:.2f}]" for m in names]
        base = r["planner"] + "-" + r["dynamics"] == r["baseline"]
        diffs = ["baseline"] * len(names) if base else [_diff(r, m) for m in names]
        cells = [r["planner"], r["dynamics"], r["agents"], r["shift"], f"{r['max_xy']:g}", f"{r['max_yaw_deg']:g}"]
        lines.append("| " + " | ".join([*cells, str(r["episodes"]), *est, *diffs]) + " |")
    lines += [
        "",
        interval_note(protocol) + " Δ: paired difference to the setting's baseline over the same scenarios and "
        "shifts (percentage points, 95 % interval); n.s. = not significant (interval contains 0).",
    ]
    return "\n".join(lines) + "\n"


def write_tables(out: Path, text: str, rows: list[dict]) -> list[Path]:
    """OUT.md (the markdown `text`) and, when there are rows, OUT.csv (the rows), each written atomically;
    returns the paths written."""
    md, csv = Path(out).with_suffix(".md"), Path(out).with_suffix(".csv")
    md.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(md) as tmp:
        tmp.write_text(text)
    if not rows:
        return [md]
    with atomic_path(csv) as tmp:
        pacsv.write_csv(pa.Table.from_pylist(rows), tmp)
    return [md, csv]


def run_and_planner(spec: Path) -> tuple[Path, str | None]:
    """The run directory and the planner (None: the run's only one) of RUN or RUN#PLANNER; an existing
    directory is a RUN, '#' and all."""
    if spec.is_dir():
        return spec, None
    run_dir, hash_, planner = str(spec).partition("#")
    if hash_ and not planner:
        raise InputError(f"{spec}: no planner after '#' (RUN#PLANNER)")
    return Path(run_dir), planner or None


def robustness_report(specs: Sequence[Path]) -> tuple[str, list[dict]]:
    """The robustness table (markdown) and its rows, of RUN or RUN#PLANNER arguments in (unshifted, shifted)
    pairs, the first pair the baseline (pipeline/episodes/paired.py)."""
    if not specs or len(specs) % 2:
        raise InputError(
            f"--mode robustness takes runs in (unshifted, shifted) pairs, the first pair the baseline; got "
            f"{len(specs)} run{'s' if len(specs) != 1 else ''}"
        )
    located = [run_and_planner(Path(spec)) for spec in specs]
    paths = [episodes_path(run_dir) for run_dir, _ in located]
    check_one_capacity([run_dir for run_dir, _ in located])
    runs = [planner_episodes(read_episodes(path), str(spec), planner)
            for spec, path, (_, planner) in zip(specs, paths, located, strict=True)]  # fmt: skip
    rows = robustness_rows(list(zip(runs[::2], runs[1::2], strict=True)))
    return robustness_markdown(rows), rows


def find_subset_runs(directory: Path, trainer: Trainer) -> dict[SubsetKey, dict[str, Path]]:
    """(K, agents, seed) -> method -> run directory of `trainer`'s runs in `directory` named
    eval-TRAINER-METHOD-K-sSEED-AGENTS with an episodes table (InputError when there is none)."""
    if not Path(directory).is_dir():
        raise InputError(f"{directory}: not a directory (--mode sne-vs-random takes one directory of runs)")
    found: dict[SubsetKey, dict[str, Path]] = defaultdict(dict)
    for run_dir in sorted(Path(directory).iterdir()):
        named = subset_run(run_dir.name, str(trainer))
        if named is not None and (run_dir / "episodes.parquet").is_file():
            key, method = named
            found[key][method] = run_dir
    if not found:
        raise InputError(
            f"{directory}: no `ecd eval` runs named eval-{trainer}-{{sne,random}}-K-sSEED-{{log,reactive}} "
            "(with episodes.parquet)"
        )
    return dict(found)


def subset_report(runs: Sequence[Path], trainer: Trainer) -> tuple[str, list[dict], list[dict]]:
    """The SNE-against-random tables (markdown: overall, then by class) and the rows of each, of `trainer`'s
    runs in the one directory `runs`."""
    if len(runs) != 1:
        raise InputError(f"--mode sne-vs-random takes one directory of runs, got {len(runs)}")
    found = find_subset_runs(runs[0], trainer)
    check_one_capacity([run_dir for methods in found.values() for run_dir in methods.values()])
    episodes: dict[SubsetKey, dict[str, PlannerEpisodes]] = {
        key: {m: planner_episodes(read_episodes(episodes_path(d)), str(d), None) for m, d in methods.items()}
        for key, methods in found.items()
    }
    protocol = one_protocol([run for methods in episodes.values() for run in methods.values()])
    rows, by_class = subset_rows(episodes), class_rows(episodes)
    text = subset_markdown(str(trainer), protocol, rows)
    if by_class:
        text += "\n" + class_markdown(str(trainer), by_class)
    return text, rows, by_class


def _compare_report(runs: Sequence[Path], baseline: str | None) -> tuple[str, list[dict]]:
    """The comparison table (markdown) and its rows."""
    rows = compare(load_groups(list(runs)), baseline)
    return markdown(rows), rows


def frames_dir(out: Path) -> Path:
    """Where `--mode failures --out OUT` draws its frames: OUT-frames/ beside OUT.md."""
    stem = Path(out).with_suffix("")
    return stem.with_name(stem.name + "-frames")


def _frame_blocks(df, render: int, out: Path | None) -> list[Block]:
    """The frames of the failure report's first failures (at most `render` per learned planner), drawn into
    frames_dir(out), as picture blocks; a sentence instead where none are drawn, and for each run whose
    episodes cannot be simulated again (its store or checkpoint not found, ...)."""
    if render == 0:
        return [Block("p", "No frames (--render 0).")]
    if out is None:
        return [Block("p", "Frames are drawn with --out only (into OUT-frames/).")]
    picks = failures.frame_picks(df, render)
    if picks.is_empty():
        return [Block("p", "No episode of a learned planner failed: no frames.")]
    from pipeline.episodes.resimulate import read_run, resimulate
    from pipeline.viz.failure_frames import LEAD, draw_failure_frames, observing

    blocks = [Block("p", f"The first failed episode of each (intention, kind) class of each learned planner, the "
                         f"largest classes first, at most {render} per planner, simulated again: left {LEAD} steps "
                         "before the step that led to the failure, right that step, with the observation tokens "
                         "the planner saw there (route: teal, road edges: magenta, agents: green; dashed: the field "
                         "of view) and the SDC's box at the failure step in violet.")]  # fmt: skip
    for (run,), members in picks.partition_by("run", as_dict=True, maintain_order=True).items():
        try:
            config, _ = read_run(Path(run))
            drawn = draw_failure_frames(resimulate(Path(run), config, members.to_dicts(), wrap=observing),
                                        frames_dir(out))  # fmt: skip
        except UserError as exc:
            blocks.append(Block("p", f"Frames of {run} not drawn: {exc.one_line()}"))
            continue
        for r, path in drawn:
            when = f"t={r['failure_step']}" if r["failure_step"] >= 0 else "the end of the episode"
            caption = (f"{r['label']} ({r['setting']}): {r['intention']}, {r['failure']} at {when}, the first of "
                       f"{r['size']} such episodes: {r['scenario_id']}")  # fmt: skip
            blocks.append(Block("img", caption, path=path))
    return blocks


def failures_report(
    runs: Sequence[Path], baseline: str | None, reference: str | None, render: int, out: Path | None
) -> tuple[list[Block], list[dict]]:
    """The failure report's blocks (pipeline/util/document.py) and its per-intention rows."""
    groups = load_groups(list(runs))
    metric = primary(groups[0].protocol)
    df = failures.episode_frame([(g.source, g.episodes) for g in groups])
    paired, notes = failures.paired_rows(df, metric, baseline)
    references = failures.reference_groups(df, reference)
    by_intention, by_family = (failures.class_rows(df, by, metric) for by in ("intention", "family"))
    kinds = ", ".join(f'"{k}"' for k in failures.KINDS)
    named = list(dict.fromkeys(map(str, runs)))
    intro = (f"{df.height} episodes of {len(groups)} planner setting{'s' * (len(groups) != 1)} in {len(named)} "
             f"run{'s' * (len(named) != 1)} ({', '.join(named)}), "
             f"protocol {groups[0].protocol}. "
             f"Each episode's first failure kind is one of {kinds}: offroad or collision, whichever happened first "
             "(offroad when both start at one step), marked 'after arrival' when the episode had arrived before it; "
             "low progress when neither happened and it did not arrive (pipeline/episodes/failures.py).")  # fmt: skip
    by_class = (f"Per planner and intention class of the SDC's logged path: episodes, {metric.name}, OR and CR, "
                "and the share of each first failure kind (%; a row's kinds sum to 100).")  # fmt: skip
    pairing = (f"Per intention, {metric.name} of each planner against its setting's baseline over the scenarios "
               "both hold with the same shifts: the paired difference in percentage points with its 95 % "
               "interval; n.s. = not significant (the interval contains 0).")  # fmt: skip
    blocks = [
        Block("h1", "Failure report"),
        Block("p", intro),
        Block("h2", "By intention"),
        Block("p", by_class),
        failures.class_block(by_intention, metric),
        Block("h2", "By scenario family"),
        Block("p", "The same per network family of the synthetic scenarios (other: ids of no family, e.g. WOMD)."),
        failures.class_block(by_family, metric),
        Block("h2", "Paired against the baseline"),
        Block("p", pairing),
        *[Block("p", n) for n in notes],
        failures.paired_block(paired) if paired else Block("p", "No planner to pair with the baseline."),
        Block("h2", "Failed by every learned planner, passed by the reference"),
    ]
    if references.is_empty():
        blocks.append(Block("p", "No idm among the runs: name a reference planner with --reference."))
    else:
        blocks += failures.reference_blocks(*failures.reference_passes(df, references))
    blocks += [Block("h2", "Frames of first failures"), *_frame_blocks(df, render, out)]
    return blocks, by_intention


def _failures(cfg: ReportConfig) -> str:
    """The failure report as markdown; with cfg.out also OUT.md, OUT.csv and OUT.html written."""
    blocks, rows = failures_report(cfg.runs, cfg.baseline, cfg.reference, cfg.render, cfg.out)
    if cfg.out is None:
        return to_markdown(blocks, Path.cwd()).rstrip("\n")
    md = Path(cfg.out).with_suffix(".md")
    text = to_markdown(blocks, md.parent)
    written = write_tables(cfg.out, text, rows)
    page = md.with_suffix(".html")
    with atomic_path(page) as tmp:
        tmp.write_text(to_html(blocks, "ecd failure report"))
    frames = sum(b.kind == "img" for b in blocks)
    drawn = f" ({frames} frames in {frames_dir(cfg.out)})" if frames else ""
    return text + "wrote " + " and ".join(str(p) for p in [*written, page]) + drawn


@dataclass(frozen=True)
class ReportConfig:
    runs: tuple[Path, ...]  # `ecd eval` output directories (robustness: RUN or RUN#PLANNER; sne-vs-random: one folder)
    mode: ReportMode  # which table (module docstring)
    trainer: Trainer  # sne-vs-random: whose runs (eval-TRAINER-...)
    baseline: str | None = None  # compare, failures: planner (name or name-dynamics) paired with; default: first
    out: Path | None = None  # also write OUT.md and OUT.csv (failures: OUT.html and OUT-frames/ too)
    reference: str | None = None  # failures: the reference planner of the "every learned planner fails" list
    render: int = 4  # failures: frames per learned planner (0: none)


def run(cfg: ReportConfig) -> str:
    """The table of cfg.mode (markdown), written to cfg.out too when given."""
    if cfg.mode not in (ReportMode.COMPARE, ReportMode.FAILURES) and cfg.baseline is not None:
        raise InputError(f"--baseline applies to --mode compare and failures; under {cfg.mode} the first run (pair) "
                         "is the baseline")  # fmt: skip
    if cfg.mode is not ReportMode.FAILURES and cfg.reference is not None:
        raise InputError(f"--reference applies to --mode failures, not {cfg.mode}")
    if cfg.render < 0:
        raise InputError(f"--render takes a number of frames per planner, 0 or more (got {cfg.render})")
    if cfg.mode is ReportMode.FAILURES:
        return _failures(cfg)
    by_class: list[dict] = []
    if cfg.mode is ReportMode.ROBUSTNESS:
        text, rows = robustness_report(cfg.runs)
    elif cfg.mode is ReportMode.SNE_VS_RANDOM:
        text, rows, by_class = subset_report(cfg.runs, cfg.trainer)
    else:
        text, rows = _compare_report(cfg.runs, cfg.baseline)
    if cfg.out is not None:
        written = write_tables(cfg.out, text, rows)
        if by_class:  # OUT-by-class.csv beside OUT.csv (another row layout)
            csv = Path(cfg.out).with_name(Path(cfg.out).name + "-by-class.csv")
            with atomic_path(csv) as tmp:
                pacsv.write_csv(pa.Table.from_pylist(by_class), tmp)
            written.append(csv)
        text += "wrote " + " and ".join(str(p) for p in written) + "\n"
    return text.rstrip("\n")
