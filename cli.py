"""`ecd`: the command-line shell. Each command builds a config and calls one pipeline function.

User errors (bad data, bad options, missing stores) print one line `error: ...` and exit 2.
"""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from pipeline.errors import InputError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="EasyChauffeur planning toolkit.")
bench_app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="Benchmarks (results go in docs/benchmarks.md)."
)
app.add_typer(bench_app, name="bench")

DEFAULT_DATA = Path("data/default")
DEFAULT_STORE = Path("data/store")
# Embedded default data (ecd synth): scenarios per split and seed.
DEFAULT_COUNTS = {"train": 160, "val": 80}  # one network run per family fills a split: all families in both
DEFAULT_SEED = 0


def user_errors(fn):
    """Turn InputError into `error: <one line>` on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except InputError as exc:
            typer.echo(f"error: {exc.one_line()}", err=True)
            raise typer.Exit(2) from None

    return wrapper


def _progress_bar():
    """A rich progress display (quiet when stderr is not a terminal)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    return Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), transient=False, disable=not sys.stderr.isatty())  # fmt: skip


def _progress(description: str):
    """A progress bar and its callback `update(done, total)`."""
    bar = _progress_bar()
    task = bar.add_task(description, total=None)

    def update(done: int, total: int) -> None:
        bar.update(task, completed=done, total=total)

    return bar, update


def ensure_default_data(data_dir: Path, workers: int = 2) -> list[tuple[str, Path]]:
    """The embedded default TFRecords (made by `ecd synth` on first use), as (split, path) pairs."""
    from pipeline.synth.run import SynthConfig, summary_table, synth_is_current

    cfg = SynthConfig(out=data_dir, train=DEFAULT_COUNTS["train"], val=DEFAULT_COUNTS["val"], seed=DEFAULT_SEED)
    if not synth_is_current(cfg):
        typer.echo(f"generating the embedded default data in {data_dir} (ecd synth, once)")
        typer.echo(summary_table(_run_synth(cfg, workers)))
    return [(split, data_dir / f"{split}.tfrecord") for split in DEFAULT_COUNTS]


def _run_synth(cfg, workers: int) -> dict:
    from pipeline.synth.run import synth

    bar = _progress_bar()
    tasks: dict = {}

    def progress(split: str, done: int, total: int) -> None:
        if split not in tasks:
            tasks[split] = bar.add_task(f"synth {split}", total=total)
        bar.update(tasks[split], completed=done, total=total)

    with bar:
        return synth(cfg, workers=workers, progress=progress)


@app.command("synth")
@user_errors
def synth_command(
    out: Annotated[
        Path, typer.Option(help="Output directory for train.tfrecord, val.tfrecord, summary.json.")
    ] = DEFAULT_DATA,
    train: Annotated[int, typer.Option(help="Training scenarios.")] = DEFAULT_COUNTS["train"],
    val: Annotated[int, typer.Option(help="Validation scenarios (from other networks).")] = DEFAULT_COUNTS["val"],
    families: Annotated[
        str, typer.Option(help="Comma-separated network families.")
    ] = "grid,roundabout,rural,highway,tjunction",
    seed: Annotated[int, typer.Option(help="Seed: the same seed gives byte-identical files.")] = DEFAULT_SEED,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes (output is identical for any count).")] = 2,
) -> None:
    """Generate WOMD-format scenarios from SUMO traffic on generated road networks."""
    from pipeline.synth.run import SynthConfig, summary_table

    names = tuple(f.strip() for f in families.split(",") if f.strip())
    cfg = SynthConfig(out=out, train=train, val=val, families=names, seed=seed)
    typer.echo(summary_table(_run_synth(cfg, workers)))


@app.command()
@user_errors
def ingest(
    sources: Annotated[
        list[str] | None,
        typer.Argument(
            help="TFRecord files, directories, globs or name@N; none: the embedded default data (train and val)"
        ),
    ] = None,
    out: Annotated[Path, typer.Option(help="Store directory.")] = DEFAULT_STORE,
    split: Annotated[str, typer.Option(help="Split to write: train, val or test.")] = "train",
    workers: Annotated[int, typer.Option(min=1, help="Worker processes (output is identical for any count).")] = 1,
    shard_index: Annotated[int, typer.Option(min=0, help="This job's index in a job array.")] = 0,
    num_shards: Annotated[
        int, typer.Option(min=1, help="Jobs in the array; job i takes files with index % n == i.")
    ] = 1,
    records_per_shard: Annotated[int, typer.Option(min=1, help="Scenarios per Parquet shard.")] = 64,
    skip_bad: Annotated[bool, typer.Option(help="Skip bad records and list them in STORE/rejects/.")] = False,
    compression: Annotated[str, typer.Option(help="auto, none or gzip.")] = "auto",
    route_epsilon: Annotated[float, typer.Option(help="RDP tolerance for the SDC route [m].")] = 0.5,
    edge_epsilon: Annotated[float, typer.Option(help="RDP tolerance for road edges [m].")] = 0.5,
    max_segment_length: Annotated[float, typer.Option(help="Cut longer rectangles into pieces [m]; 0 = never.")] = 10.0,
    default_data: Annotated[Path, typer.Option(help="Where the embedded default data is generated.")] = DEFAULT_DATA,
) -> None:
    """Convert WOMD tf.Example TFRecords into the Parquet scenario store (resumable)."""
    from pipeline.ingest import IngestConfig, run
    from pipeline.segments import SegmentConfig
    from pipeline.tfrecord import Compression

    try:
        comp = Compression(compression)
    except ValueError:
        raise InputError(f"unknown compression {compression!r}; expected auto, none or gzip") from None
    segments = SegmentConfig(route_epsilon=route_epsilon, edge_epsilon=edge_epsilon,
                             max_segment_length=max_segment_length)  # fmt: skip
    jobs = [(split, list(sources))] if sources else [(s, [str(p)]) for s, p in ensure_default_data(default_data)]
    for job_split, job_sources in jobs:
        cfg = IngestConfig(
            sources=tuple(job_sources), out=out, split=job_split, shard_index=shard_index, num_shards=num_shards,
            records_per_shard=records_per_shard, skip_bad=skip_bad, compression=comp, segments=segments,
        )  # fmt: skip
        bar, update = _progress(f"ingest {job_split}")
        with bar:
            result = run(cfg, workers=workers, progress=update)
        state = "manifest written" if result.finalized else "waiting for the other jobs of the array"
        typer.echo(
            f"{out}: split={result.split}: {result.num_scenarios} scenarios, {result.num_rejected} rejected, "
            f"{result.num_shards} shards ({result.units_done_before} already done), "
            f"{result.store_bytes / 2**20:.2f} MiB; {state}"
        )


@app.command()
@user_errors
def inspect(store: Annotated[Path, typer.Argument(help="Store directory.")] = DEFAULT_STORE) -> None:
    """Print counts, sizes, agent/type statistics and the manifest summary of a store."""
    from pipeline.store_info import describe

    typer.echo(describe(store))


@app.command()
@user_errors
def render(
    store: Annotated[Path, typer.Argument(help="Store directory.")] = DEFAULT_STORE,
    split: Annotated[str, typer.Option(help="Split to draw from.")] = "val",
    out: Annotated[Path, typer.Option(help="Directory for the PNGs.")] = Path("renders"),
    ids: Annotated[str | None, typer.Option(help="Comma-separated scenario ids.")] = None,
    match: Annotated[str | None, typer.Option(help="Regular expression the scenario id must contain.")] = None,
    limit: Annotated[int | None, typer.Option(min=0, help="At most this many scenarios.")] = None,
    t: Annotated[int, typer.Option(help="Step to draw (0..90; 10 is the current step).")] = 10,
    view: Annotated[float, typer.Option(help="Half-width of the window around the SDC [m]; 0 = whole map.")] = 60.0,
    grid: Annotated[Path | None, typer.Option(help="Instead: one PNG with a panel per group (see --group).")] = None,
    group: Annotated[
        str, typer.Option(help="With --grid: regex whose first group names a panel's group (first scenario each).")
    ] = r"^synth-[a-z]+-([a-z]+)-",
    run: Annotated[
        Path | None, typer.Option(help="Instead: re-simulate episodes of this `ecd eval` output and animate them.")
    ] = None,
    failed: Annotated[bool, typer.Option(help="With --run: only episodes with a collision or offroad.")] = False,
    format: Annotated[str, typer.Option(help="With --run: gif (animation) or png (4 frames, 2 x 2).")] = "gif",
) -> None:
    """Draw scenarios (roadgraph by type, agent boxes, SDC path) as PNGs, or episodes of an eval run."""
    import re

    from pipeline.loader import ScenarioStore
    from pipeline.render import render_grid_png, render_store

    chosen = [i.strip() for i in ids.split(",") if i.strip()] if ids else None
    if run is not None:
        from pipeline.render_rollout import render_episodes

        paths = render_episodes(run, out, chosen, failed, limit, format)
        typer.echo(f"wrote {len(paths)} {format.upper()}s to {out}")
        return
    if grid is None:
        paths = render_store(store, split, out, ids=chosen, match=match, limit=limit, t=t, view=view or None)
        typer.echo(f"wrote {len(paths)} PNGs to {out}")
        return
    try:
        pattern = re.compile(group)
    except re.error as exc:
        raise InputError(f"--group is not a valid regular expression: {exc}") from None
    reader = ScenarioStore(store)
    firsts: dict[str, str] = {}
    for sid in chosen or reader.ids(split):
        m = pattern.search(sid)
        if m and m.groups() and m.group(1) not in firsts:
            firsts[m.group(1)] = sid
    if not firsts:
        raise InputError(f"no scenario id of split '{split}' matches --group {group!r}")
    batch = reader.load(split, list(firsts.values()))
    panels = [(batch, b, f"{name}: {sid}") for b, (name, sid) in enumerate(firsts.items())]
    typer.echo(f"wrote {render_grid_png(panels, grid, t=t, view=view or None)}")


@app.command("eval")
@user_errors
def eval_command(
    store: Annotated[Path, typer.Option(help="Scenario store.")] = DEFAULT_STORE,
    split: Annotated[str, typer.Option(help="Split to evaluate.")] = "val",
    planner: Annotated[
        str, typer.Option(help="Comma-separated planners: expert, constant-velocity, idm, or checkpoint directories.")
    ] = "expert",
    dynamics: Annotated[
        str | None, typer.Option(help="SDC dynamics bicycle|delta (default per planner: expert delta, others bicycle).")
    ] = None,
    agents: Annotated[str, typer.Option(help="Other objects: log (replay) or reactive (IDM).")] = "log",
    shift: Annotated[str, typer.Option(help="Ego-Shifting: none, axis, yaw or both.")] = "none",
    max_xy: Annotated[float, typer.Option(help="Largest xy shift [m] (default: the paper's LIGHT, 1 m).")] = 1.0,
    max_yaw: Annotated[float, typer.Option(help="Largest yaw shift [deg] (default: LIGHT, 4 deg).")] = 4.0,
    seed: Annotated[int, typer.Option(help="Shift seed: the same seed gives every planner the same shifts.")] = 0,
    sweep: Annotated[
        bool, typer.Option(help="Run the paper's grid of max yaw x max xy and draw sweep.png/svg.")
    ] = False,
    sweep_xy: Annotated[str, typer.Option(help="--sweep: max xy values [m].")] = "0,1,2,3,4,5",
    sweep_yaw: Annotated[str, typer.Option(help="--sweep: max yaw values [deg].")] = "0,4,8,15,20",
    limit: Annotated[int | None, typer.Option(min=1, help="Only the split's first N scenarios.")] = None,
    batch: Annotated[int, typer.Option(min=1, help="Scenarios simulated together.")] = 64,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    out: Annotated[Path, typer.Option(help="Output directory (resumes when re-run with the same arguments).")] = Path(
        "runs/eval"
    ),
) -> None:
    """Closed-loop evaluation: episodes.parquet and AR/OR/CR/PR with 95 % intervals per planner and setting."""
    import math

    from pipeline.evaluate import (
        EvalPlan,
        PlannerSpec,
        check_agents,
        evaluate,
        make_setting,
        markdown_table,
        parse_float_list,
        resolve_planner,
        sweep_settings,
    )  # fmt: skip
    from sim.shift import SHIFT_MODES, ShiftConfig

    names = [p.strip() for p in planner.split(",") if p.strip()]
    if not names:
        raise InputError("--planner: name at least one planner")
    specs = tuple(PlannerSpec(n, p.dynamics, p.name) for n, p in ((n, resolve_planner(n, dynamics)) for n in names))
    check_agents(agents)
    if shift not in SHIFT_MODES:
        raise InputError(f"unknown shift {shift!r}; expected one of {', '.join(SHIFT_MODES)}")
    if sweep:
        xs, ys = parse_float_list(sweep_xy, "--sweep-xy"), parse_float_list(sweep_yaw, "--sweep-yaw")
        for y in ys:  # validate every magnitude before running anything
            ShiftConfig(mode="yaw", max_yaw=math.radians(y))
        for x in xs:
            ShiftConfig(mode="axis", max_xy=x)
        settings = tuple(sweep_settings(agents, xs, ys, seed))
    else:
        settings = (make_setting(agents, shift, max_xy, max_yaw, seed),)
    plan = EvalPlan(store, split, specs, settings, limit, batch, sweep)
    bar = _progress_bar()
    tasks: dict = {}

    def progress(label: str, done: int, total: int) -> None:
        if label not in tasks:
            tasks[label] = bar.add_task(label, total=total)
        bar.update(tasks[label], completed=done, total=total)

    with bar:
        rows = evaluate(plan, out, resolve_device(device), progress)
    typer.echo(markdown_table(rows))
    timing = json.loads((out / "timing.json").read_text())
    rate = timing["episodes"] / timing["seconds"] if timing["seconds"] else float("nan")
    typer.echo(f"{timing['episodes']} episodes simulated in {timing['seconds']:.1f} s ({rate:.1f} episodes/s)")
    typer.echo(f"wrote {out}/episodes.parquet, summary.md/csv/json" + (", sweep.png/svg" if sweep else ""))


@app.command()
@user_errors
def report(
    runs: Annotated[list[Path], typer.Argument(help="`ecd eval` output directories.")],
    baseline: Annotated[
        str | None,
        typer.Option(help="Planner (name or name-dynamics) the others are compared with; default: the first."),
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Also write the table to OUT.md and OUT.csv.")] = None,
) -> None:
    """Merge evaluation runs into one table with paired differences to a baseline."""
    from pipeline.report import compare, load_groups, markdown, write_report

    rows = compare(load_groups(runs), baseline)
    typer.echo(markdown(rows))
    if out is not None:
        md, csv = write_report(rows, out)
        typer.echo(f"wrote {md} and {csv}")


@app.command()
@user_errors
def tokenise(
    store: Annotated[Path, typer.Option(help="Scenario store.")] = DEFAULT_STORE,
    split: Annotated[str, typer.Option(help="Split to tokenise.")] = "train",
    dynamics: Annotated[str, typer.Option(help="Action space of the expert labels: bicycle or waypoints.")] = "bicycle",
    subset: Annotated[Path | None, typer.Option(help="Subset manifest (JSON with 'ids', or one id per line).")] = None,
    out: Annotated[Path | None, typer.Option(help="Output directory (default STORE/tokens/SPLIT-DYNAMICS).")] = None,
    chunk: Annotated[int, typer.Option(min=1, help="Scenarios per shard.")] = 32,
    ego_token: Annotated[
        bool, typer.Option(help="Waypoints: include the ego token (SPEC omits it; see docs/model.md).")
    ] = True,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "cpu",
) -> None:
    """Replay logs and write tokenised Parquet shards (tokens, mask, expert action per scenario-step)."""
    from pipeline.tokenise import tokenise_store

    if dynamics == "bicycle" and not ego_token:
        raise InputError("--no-ego-token is for waypoints only (the bicycle model always has the ego token)")
    target = out or default_token_dir(store, split, dynamics, subset, ego_token)
    bar, update = _progress(f"tokenise {split} ({dynamics})")
    with bar:
        man = tokenise_store(store, split, dynamics, target, subset, chunk, resolve_device(device), update, ego_token)
    typer.echo(
        f"{target}: {man['total_rows']} samples from {man['scenarios']} scenarios in {len(man['shards'])} shards"
    )


def default_token_dir(store: Path, split: str, dynamics: str, subset: Path | None, ego_token: bool = True) -> Path:
    import hashlib

    tag = f"-{hashlib.sha256(str(Path(subset).resolve()).encode()).hexdigest()[:8]}" if subset else ""
    return Path(store) / "tokens" / f"{split}-{dynamics}{'' if ego_token else '-noego'}{tag}"


@app.command()
@user_errors
def train(
    policy: Annotated[str, typer.Option(help="Training method: il (behaviour cloning).")] = "il",
    dynamics: Annotated[str, typer.Option(help="Action space: bicycle or waypoints.")] = "bicycle",
    store: Annotated[Path, typer.Option(help="Scenario store.")] = DEFAULT_STORE,
    split: Annotated[str, typer.Option(help="Training split.")] = "train",
    subset: Annotated[Path | None, typer.Option(help="Subset manifest of training scenario ids.")] = None,
    tokens: Annotated[
        Path | None, typer.Option(help="Tokenised shards (default STORE/tokens/SPLIT-DYNAMICS, made if missing).")
    ] = None,
    out: Annotated[Path, typer.Option(help="Run directory.")] = Path("runs/il"),
    preset: Annotated[str, typer.Option(help="Model size: paper (BERT-mini) or tiny (CPU).")] = "paper",
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 1e-4,
    lr_schedule: Annotated[str, typer.Option(help="constant (paper) or cosine (to 0 over --epochs).")] = "constant",
    warmup_steps: Annotated[int, typer.Option(help="Linear learning-rate warm-up steps.")] = 0,
    epochs: Annotated[int, typer.Option(help="Passes over the training samples.")] = 5,
    batch_size: Annotated[int, typer.Option(help="Samples per optimiser step per process (paper: 6 x 500).")] = 3000,
    weights: Annotated[str | None, typer.Option(help="L1 weights per action dimension (default: the paper's).")] = None,
    loss_units: Annotated[
        str, typer.Option(help="Weights apply to normalized actions (range -> [-1, 1]) or raw ones.")
    ] = "normalized",
    seed: Annotated[int, typer.Option(help="Seed of initialisation and sample order.")] = 0,
    val_every: Annotated[int, typer.Option(min=0, help="Closed-loop validation every n epochs (0: never).")] = 1,
    val_split: Annotated[str, typer.Option(help="Validation split.")] = "val",
    val_limit: Annotated[int | None, typer.Option(min=1, help="Validate on the first N scenarios only.")] = None,
    val_agents: Annotated[str, typer.Option(help="Validation agents: log or reactive.")] = "log",
    max_minutes: Annotated[float | None, typer.Option(help="Stop (and save) after this many minutes.")] = None,
    ego_token: Annotated[bool, typer.Option(help="Waypoints: tokens with the ego token (SPEC omits it).")] = True,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out with the same configuration.")] = False,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
) -> None:
    """Train the planner (IL: weighted L1 on expert actions); single process or torchrun (DDP)."""
    from pipeline.evaluate import check_agents, parse_float_list
    from pipeline.train_il import ILConfig, train_il

    if policy != "il":
        raise InputError(f"unknown policy {policy!r}; this version trains: il")
    check_agents(val_agents)
    w = tuple(parse_float_list(weights, "--weights")) if weights else ()
    cfg = ILConfig(
        dynamics=dynamics, preset=preset, lr=lr, lr_schedule=lr_schedule, warmup_steps=warmup_steps, epochs=epochs,
        batch_size=batch_size, weights=w, loss_units=loss_units, seed=seed,
        val_every=val_every, val_split=val_split, val_limit=val_limit, val_agents=val_agents, max_minutes=max_minutes,
        ego_token=ego_token,
    )  # fmt: skip
    token_dir = tokens or default_token_dir(store, split, dynamics, subset, ego_token)
    bar = _progress_bar()
    task = bar.add_task(f"train il-{dynamics} ({preset})", total=None)

    def progress(done: int, total: int, loss: float) -> None:
        bar.update(task, completed=done, total=total, description=f"train il-{dynamics} ({preset}) loss {loss:.4f}")

    with bar:
        summary = train_il(cfg, store, token_dir, out, resume, resolve_device(device), progress, split, subset)
    val = summary.get("validation")
    tail = (
        f"; validation AR {float(val['AR']):.1f} %, OR {float(val['OR']):.1f} %, CR {float(val['CR']):.1f} %"
        if val
        else ""
    )
    typer.echo(f"{out}: {summary['steps']} steps, {summary['samples']} samples in {summary['seconds']:.0f} s{tail}")


@app.command()
@user_errors
def sample(
    method: Annotated[str, typer.Option(help="Sampling method: random.")] = "random",
    k: Annotated[int, typer.Option(help="Scenarios to choose.")] = 400,
    store: Annotated[Path, typer.Option(help="Scenario store.")] = DEFAULT_STORE,
    split: Annotated[str, typer.Option(help="Split to choose from.")] = "train",
    seed: Annotated[int, typer.Option(help="Seed.")] = 0,
    out: Annotated[Path, typer.Option(help="Subset manifest to write (JSON).")] = Path("runs/subset.json"),
) -> None:
    """Write a subset manifest of K training scenarios (for --subset)."""
    from pipeline.sample import write_subset

    man = write_subset(store, split, method, k, seed, out)
    typer.echo(f"wrote {out}: {len(man['ids'])} of split {split!r} ({method}, seed {seed})")


@app.command()
@user_errors
def rollout(
    store: Annotated[Path, typer.Argument(help="Store directory.")] = DEFAULT_STORE,
    split: Annotated[str, typer.Option(help="Split of the scenario.")] = "val",
    scenario: Annotated[str | None, typer.Option(help="Scenario id (default: the split's first).")] = None,
    planner: Annotated[str, typer.Option(help="expert, constant-velocity, idm or a checkpoint directory.")] = "expert",
    dynamics: Annotated[
        str | None, typer.Option(help="SDC dynamics bicycle|delta (default: the planner's own; expert: delta).")
    ] = None,
    agents: Annotated[str, typer.Option(help="Other objects: log (replay) or reactive (IDM).")] = "log",
    out: Annotated[Path, typer.Option(help="Output: .gif (animation) or .png (4 frames, 2 x 2).")] = Path(
        "renders/rollout.gif"
    ),
    view: Annotated[float, typer.Option(min=1.0, help="Half-width of the window around the SDC [m].")] = 45.0,
    every: Annotated[int, typer.Option(min=1, help="GIF: draw every n-th step.")] = 2,
    dpi: Annotated[int, typer.Option(min=20, help="Resolution (7.2 x 5.4 inch frames).")] = 80,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "cpu",
) -> None:
    """Simulate one scenario in closed loop and render it (boxes, road edges, metric flags)."""
    from pipeline.evaluate import check_agents, resolve_planner
    from pipeline.loader import ScenarioStore
    from pipeline.render_rollout import render_rollout
    from sim.config import SimConfig
    from sim.env import Simulator
    from sim.rollout import episode_flags
    from sim.rollout import rollout as run_rollout

    chosen = resolve_planner(planner, dynamics)
    check_agents(agents)
    cfg = SimConfig(dynamics=chosen.dynamics, agents=agents)
    reader = ScenarioStore(store)
    sid = scenario or reader.ids(split)[0]
    sc = reader.load(split, [sid], device=resolve_device(device))
    result = run_rollout(Simulator(sc, cfg), chosen.act, record=True)
    flags = {k: v[0].item() for k, v in episode_flags(result.final).items()}
    title = f"{sid}  {chosen.name} ({chosen.dynamics}, {agents} agents)"
    path = render_rollout(sc.to("cpu"), _cpu_rollout(result), 0, out, title=title, every=every, view=view, dpi=dpi)
    summary = ", ".join(f"{k}={flags[k]:.3g}" if isinstance(flags[k], float) else f"{k}={flags[k]}" for k in flags)
    typer.echo(f"wrote {path}: {summary}")


def _cpu_rollout(result):
    from dataclasses import replace

    trace = result.trace
    moved = {k: getattr(trace, k).cpu() for k in ("xyz", "yaw", "valid", "t")}
    return replace(
        result, final=result.final.to("cpu"), steps={k: v.cpu() for k, v in result.steps.items()},
        trace=replace(trace, **moved),
    )  # fmt: skip


@bench_app.command("ingest")
@user_errors
def bench_ingest(
    source: Annotated[Path, typer.Option(help="A one-record WOMD TFRecord to replicate.")] = Path(
        "../shared/data/womd/motion_data_one_example.tfrecord"
    ),
    records: Annotated[int, typer.Option(min=1, help="Records in the replicated input.")] = 200,
    workers: Annotated[str, typer.Option(help="Comma-separated worker counts to time.")] = "1,2",
    batch: Annotated[int, typer.Option(min=1, help="Loader batch size.")] = 32,
    device: Annotated[str, typer.Option(help="Loader target device: auto, cpu or cuda.")] = "cpu",
) -> None:
    """Time ingest (scenarios/s per core) and the loader (scenarios/s) on a replicated real record."""
    from pipeline.bench_ingest import run_bench

    counts = [int(w) for w in workers.split(",") if w.strip()]
    typer.echo(run_bench(source, records, counts, batch, resolve_device(device)))


@bench_app.command("synth")
@user_errors
def bench_synth(
    scenarios: Annotated[int, typer.Option(min=1, help="Training scenarios per timed run (val: a quarter).")] = 64,
    workers: Annotated[str, typer.Option(help="Comma-separated worker counts to time.")] = "1,2",
) -> None:
    """Time `ecd synth` end to end (scenarios/s, bytes per scenario) and per stage for each family."""
    from pipeline.synth.bench import run_bench

    typer.echo(run_bench(scenarios, [int(w) for w in workers.split(",") if w.strip()]))


@bench_app.command("sim")
@user_errors
def bench_sim(
    store: Annotated[
        Path, typer.Option(help="Scenario store (default: the embedded data, ingested on first use).")
    ] = DEFAULT_STORE,
    split: Annotated[str, typer.Option(help="Split whose scenarios are tiled to each batch size.")] = "train",
    batch: Annotated[str, typer.Option(help="Comma-separated batch sizes B.")] = "16,64,256,1024",
    agents: Annotated[str, typer.Option(help="Comma-separated agent settings: log, reactive.")] = "log,reactive",
    slots: Annotated[str, typer.Option(help="Comma-separated object-slot counts (padded).")] = "128",
    edge_cache: Annotated[
        str, typer.Option(help="Comma-separated road-edge cache sizes (points per scenario).")
    ] = "512",
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "cpu",
) -> None:
    """Simulator throughput (scenario-steps/s, object-steps/s) and peak memory per configuration."""
    from sim.bench import run_bench
    from sim.config import AGENTS

    ints = lambda text, name: _int_list(text, name)  # noqa: E731
    agent_list = [a.strip() for a in agents.split(",") if a.strip()]
    bad = [a for a in agent_list if a not in AGENTS]
    if bad or not agent_list:
        raise InputError(f"--agents: unknown setting {bad[0] if bad else agents!r}; expected log or reactive")
    _ensure_store(store)
    typer.echo(
        run_bench(
            store, split, ints(batch, "--batch"), agent_list, ints(slots, "--slots"), ints(edge_cache, "--edge-cache"),
            resolve_device(device),
        )
    )  # fmt: skip


@bench_app.command("model")
@user_errors
def bench_model(
    store: Annotated[Path, typer.Option(help="Scenario store.")] = DEFAULT_STORE,
    split: Annotated[str, typer.Option(help="Split to tokenise and train on.")] = "train",
    batch: Annotated[int, typer.Option(min=1, help="Scenarios for the online tokeniser.")] = 256,
    preset: Annotated[str, typer.Option(help="Comma-separated model presets.")] = "tiny,paper",
    train_batch: Annotated[str, typer.Option(help="Comma-separated training batch sizes.")] = "256,1024",
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "cpu",
) -> None:
    """Tokeniser (online, offline) and IL training throughput."""
    from model.bench import run_bench
    from model.network import PRESETS

    presets = [p.strip() for p in preset.split(",") if p.strip()]
    bad = [p for p in presets if p not in PRESETS]
    if bad or not presets:
        raise InputError(f"--preset: unknown preset {bad[0] if bad else preset!r}; expected {', '.join(PRESETS)}")
    _ensure_store(store)
    typer.echo(run_bench(store, split, batch, presets, _int_list(train_batch, "--train-batch"), resolve_device(device)))


def _int_list(text: str, name: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"{name}: expected comma-separated positive integers, got {text!r}") from None
    if not values or min(values) <= 0:
        raise InputError(f"{name}: expected comma-separated positive integers, got {text!r}")
    return values


def _ensure_store(store: Path) -> None:
    """The default store path is filled from the embedded data on first use; others must exist."""
    if (store / "manifest.json").is_file():
        return
    if store != DEFAULT_STORE:
        raise InputError(f"{store}: not a scenario store (no manifest.json); run `ecd ingest` first")
    typer.echo(f"{store}: ingesting the embedded default data first")
    ingest(sources=None, out=store)


def resolve_device(name: str) -> str:
    """auto -> cuda when available, else cpu; an unknown name or missing CUDA is a user error."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name not in ("cpu", "cuda"):
        raise InputError(f"unknown device {name!r}; expected auto, cpu or cuda")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda requested but CUDA is not available")
    return name


if __name__ == "__main__":
    app()
