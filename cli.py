"""`ecd`: the command-line shell. Each command turns its options into one config object and calls
one `pipeline.<stage>.run(config)`; it holds no logic of its own.

User errors (bad data, bad options, missing stores: `sim.errors.UserError`) print one line
`error: ...` and exit 2; so do OS write errors (full disk, quota, read-only file system,
permissions, too many open files). Ctrl-C prints one line `interrupted: ...` and exits 130. In
every case the finished parts are kept and the same command resumes (docs/store.md, Faults).
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import sys
from pathlib import Path
from typing import Annotated

import typer
from typer.core import TyperGroup
from typer.exceptions import TyperException

from pipeline.episodes.eval_config import EvalConfig
from pipeline.episodes.eval_config import run_record_options as eval_run_options
from pipeline.store.embed_config import EmbedConfig
from pipeline.store.embed_config import plan_record_options as embed_plan_options
from pipeline.store.sample_config import SampleConfig
from pipeline.tokens.tokenise_config import TokeniseConfig
from pipeline.tokens.tokenise_config import plan_record_options as token_plan_options
from pipeline.training.il_config import ILConfig, RunControl
from pipeline.training.il_config import run_record_options as il_run_options
from pipeline.training.ppo_config import PPOConfig, PPOControl
from pipeline.training.ppo_config import run_record_options as ppo_run_options
from pipeline.util.atomic import WriteError, describe_write_error, write_errno
from pipeline.util.config_cli import command_name, config_command
from pipeline.util.defaults import (
    DEFAULT_COUNTS,
    DEFAULT_DATA,
    DEFAULT_SEED,
    DEFAULT_STORE,
    SYNTH_MAX_RUNS,
)  # fmt: skip
from pipeline.util.device import Device, resolve_device
from pipeline.util.lock import release_all
from pipeline.util.parse import choice_list, float_list, int_list, split_list
from pipeline.util.stage_choices import (
    Critic,
    Format,
    Mode,
    PcaMode,
    RecordFormat,
    ReportMode,
    Trainer,
)
from pipeline.womd.tfrecord import Compression
from sim.choices import Agents, Dynamics, IdmMode, Protocol
from sim.errors import UserError


def _policy_alias(args: list[str]) -> list[str]:
    """`ecd train --policy il|ppo ...` (the one command of earlier versions; il when --policy is absent)
    as `ecd train il|ppo ...`."""
    if len(args) < 2 or args[0] != "train" or args[1] in ("il", "ppo", "--help") or not args[1].startswith("--"):
        return args
    rest, policy = args[1:], "il"
    for k, arg in enumerate(rest):
        if arg == "--policy" and k + 1 < len(rest):
            policy, rest = rest[k + 1], rest[:k] + rest[k + 2 :]
            break
        if arg.startswith("--policy="):
            policy, rest = arg.split("=", 1)[1], rest[:k] + rest[k + 1 :]
            break
    return ["train", policy, *rest]


class OneLineErrors(TyperGroup):
    """Click's own usage errors (unknown option, bad choice, missing argument) as one line too."""

    def main(self, args=None, *rest, standalone_mode: bool = True, **kwargs):
        args = _policy_alias(list(sys.argv[1:] if args is None else args))
        if not standalone_mode:
            return super().main(args, *rest, standalone_mode=False, **kwargs)
        try:
            code = super().main(args, *rest, standalone_mode=False, **kwargs)
        except TyperException as exc:  # click.ClickException and its usage errors
            message = " ".join(exc.format_message().replace("Value error, ", "").split())
            if type(exc).__name__ == "NoArgsIsHelpError":  # `ecd` or `ecd bench` alone: the help
                typer.echo(message, err=True)
            else:
                typer.echo(f"error: {message} (see --help)", err=True)
            sys.exit(getattr(exc, "exit_code", 2))
        except KeyboardInterrupt:  # outside a command (user_errors reports those)
            code = 130
        if code == 130 and not _INTERRUPTED:  # typer turns a Ctrl-C it catches into a silent 130
            typer.echo("interrupted: ecd stopped", err=True)
        _INTERRUPTED.clear()
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(
    cls=OneLineErrors,
    add_completion=False,
    rich_markup_mode="markdown",
    no_args_is_help=True,
    help="EasyChauffeur planning toolkit.",
)
bench_app = typer.Typer(
    add_completion=False,
    rich_markup_mode="markdown",
    no_args_is_help=True,
    help="Benchmarks (results: docs/benchmarks.md).",
)
render_app = typer.Typer(
    add_completion=False,
    rich_markup_mode="markdown",
    no_args_is_help=True,
    help="Pictures of scenarios and of episodes.",
)
app.add_typer(bench_app, name="bench")
app.add_typer(render_app, name="render")
merge_app = typer.Typer(
    add_completion=False,
    rich_markup_mode="markdown",
    no_args_is_help=True,
    help="Join the shards of a sharded eval or embed.",
)
app.add_typer(merge_app, name="merge")

DeviceOpt = Annotated[Device, typer.Option(help="auto (cuda when available), cpu or cuda.")]
StoreOpt = Annotated[Path, typer.Option(help="Scenario store.")]
StoreArg = Annotated[Path, typer.Argument(help="Store directory.")]
SplitOpt = Annotated[str, typer.Option(help="Split: train, val or test.")]
AgentsOpt = Annotated[Agents, typer.Option(help="Other objects: log (replay) or reactive (IDM).")]
IdmOpt = Annotated[IdmMode, typer.Option(help="Reactive agents: Waymax's IDM conventions or ecd's (docs/sim.md).")]
ProtocolOpt = Annotated[
    Protocol, typer.Option(help="full-episode (the published numbers) or end-at-arrival (docs/evaluation.md).")
]
IdsOpt = Annotated[str | None, typer.Option(help="Comma-separated scenario ids.")]
LimitOpt = Annotated[int | None, typer.Option(min=0, help="At most this many.")]


# What a stopped command keeps and how it goes on: (kept, re-run), by command path; default: None's.
_RESUME = {
    None: ("finished parts are kept", "re-run the same command to resume"),
    "train il": ("the last checkpoint is kept", "re-run the same command with --resume to continue"),
    "train ppo": ("the last checkpoint is kept", "re-run the same command with --resume to continue"),
    "synth": ("its finished simulation runs are kept", "re-run the same command to resume"),
}
_INTERRUPTED: list[str] = []  # the commands that reported a Ctrl-C (OneLineErrors.main then stays quiet)


def _how_to_go_on(command: str) -> tuple[str, str]:
    """(what a stopped `ecd COMMAND` keeps, how to go on)."""
    return _RESUME.get(command, _RESUME[None])


def _command_path(fn) -> str:
    """`ingest`, `train il`, `bench ingest`: the running command's path without the program name."""
    return command_name() or fn.__name__


def _torch_write_failure(exc: BaseException) -> bool:
    """torch.save's C++ writer fails on a full disk with a RuntimeError, not an OSError."""
    text = str(exc)
    return type(exc) is RuntimeError and ("PytorchStreamWriter" in text or "inline_container" in text)


def _write_failure_line(exc: BaseException, command: str, out: object) -> str | None:
    """The one line of an OS write error (or torch.save's) that no stage turned into a UserError."""
    kept, rerun = _how_to_go_on(command)
    resume, stage = f"{rerun} ({kept})", f"ecd {command}"
    under = f"a file under {out}" if out else None
    if _torch_write_failure(exc):
        reason = str(exc).splitlines()[0][:160]
        return (f"{stage}: cannot write {under or 'a checkpoint'}: PyTorch's writer failed ({reason}), most likely "
                f"no space left on device or over quota; free space, then {resume}")  # fmt: skip
    code = write_errno(exc)
    if code is None:
        return None
    verb = "write" if code in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG) else "open"
    return describe_write_error(getattr(exc, "filename", None) or under, code, stage=stage, resume=resume, verb=verb)


# The commands whose --out names a file (a manifest, a picture, a report's OUT.md); every other --out is a folder.
FILE_OUTPUTS = frozenset({"report", "sample", "rollout", "render grid"})


def check_out(command: str, out: object) -> None:
    """Refuse, before anything is written, an --out that cannot be what `command` writes there: a
    file where a folder goes (or a folder where a file goes), or a path under a file."""
    if out is None:
        return
    path = Path(str(out))
    for parent in path.parents:
        if parent.exists() and not parent.is_dir():
            raise UserError(f"--out {path}: {parent} is a file, not a folder; choose another --out")
    if command in FILE_OUTPUTS:
        if path.is_dir():
            raise UserError(f"--out {path}: is a folder; ecd {command} writes a file there; choose another --out")
    elif path.exists() and not path.is_dir():
        raise UserError(f"--out {path}: is a file; ecd {command} writes a folder there; choose another --out")


def user_errors(fn):
    """Turn a UserError into `error: <one line>` on stderr and exit code 2; so too an OS write error
    (full disk, quota, read-only, permissions, open files) and torch.save's failure on a full disk.
    Ctrl-C: `interrupted: <command> stopped; ...` on stderr and exit code 130."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        command = _command_path(fn)
        try:
            check_out(command, kwargs.get("out"))
            return fn(*args, **kwargs)
        except WriteError as exc:
            kept, rerun = _how_to_go_on(command)
            typer.echo(f"error: {exc.describe(f'ecd {command}', f'{rerun} ({kept})')}", err=True)
            raise typer.Exit(2) from None
        except UserError as exc:
            typer.echo(f"error: {exc.one_line()}", err=True)
            raise typer.Exit(2) from None
        except (OSError, RuntimeError) as exc:  # the last resort for writes outside pipeline.util.atomic
            line = _write_failure_line(exc, command, kwargs.get("out"))
            if line is None:
                raise
            typer.echo(f"error: {line}", err=True)
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            kept, rerun = _how_to_go_on(command)
            _INTERRUPTED.append(command)
            typer.echo(f"interrupted: ecd {command} stopped; {kept}: {rerun}", err=True)
            raise typer.Exit(130) from None
        finally:
            release_all()  # the command's writer locks: it has stopped writing

    return wrapper


class _Bars:
    """`progress(label, done, total)` as rich progress bars, one per label (quiet off a terminal)."""

    def __init__(self) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        self.bar = Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                            TimeRemainingColumn(), disable=not sys.stderr.isatty())  # fmt: skip
        self.tasks: dict[str, int] = {}

    def __call__(self, label: str, done: int, total: int) -> None:
        head = label.split(" loss ")[0]  # a changing suffix (training loss) updates one bar
        if head not in self.tasks:
            self.tasks[head] = self.bar.add_task(label, total=total)
        self.bar.update(self.tasks[head], completed=done, total=total, description=label)

    def __enter__(self) -> _Bars:
        self.bar.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.bar.__exit__(*exc)


def _ids(text: str | None) -> tuple[str, ...]:
    return tuple(split_list(text)) if text else ()


@app.command("synth")
@user_errors
def synth_command(
    out: Annotated[Path, typer.Option(help="Output directory for train/val.tfrecord, summary.json.")] = DEFAULT_DATA,
    train: Annotated[int, typer.Option(help="Training scenarios.")] = DEFAULT_COUNTS["train"],
    val: Annotated[int, typer.Option(help="Validation scenarios (from other networks).")] = DEFAULT_COUNTS["val"],
    families: Annotated[str, typer.Option(help="Comma-separated network families.")] = (
        "grid,roundabout,rural,highway,tjunction"
    ),
    seed: Annotated[int, typer.Option(help="Seed: the same seed gives byte-identical files.")] = DEFAULT_SEED,
    mix: Annotated[
        str,
        typer.Option(
            help="The training split's mix: uniform, long-tail, balanced, or a spec of FAMILY=weight and "
            "intention.CLASS<=share / manoeuvre.CLASS<=share items (docs/synth.md)."
        ),
    ] = "uniform",
    val_mix: Annotated[str | None, typer.Option(help="The validation split's mix (default: --mix).")] = None,
    max_runs: Annotated[
        int, typer.Option(min=1, help="Simulation runs per split at most (a mix's caps need more).")
    ] = SYNTH_MAX_RUNS,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes (output is identical for any count).")] = 2,
) -> None:
    """Generate WOMD-format scenarios from SUMO traffic on generated road networks."""
    from pipeline import synthesize
    from pipeline.synth.generate import SynthConfig
    from pipeline.synth.mix import parse_mix

    train_mix, valid_mix = parse_mix(mix).spec(), parse_mix(mix if val_mix is None else val_mix).spec()
    cfg = SynthConfig(out=out, train=train, val=val, families=tuple(split_list(families)), seed=seed,
                      max_runs=max_runs, mix=train_mix, val_mix=valid_mix)  # fmt: skip
    with _Bars() as bars:
        typer.echo(synthesize.run(synthesize.SynthStageConfig(cfg, workers), bars))


@app.command()
@user_errors
def ingest(
    sources: Annotated[
        list[str] | None,
        typer.Argument(help="TFRecord files, directories, globs or name@N; none: the embedded default data"),
    ] = None,
    out: Annotated[Path, typer.Option(help="Store directory.")] = DEFAULT_STORE,
    split: SplitOpt = "train",
    workers: Annotated[int, typer.Option(min=1, help="Worker processes (output is identical for any count).")] = 1,
    shard_index: Annotated[int, typer.Option(min=0, help="This job's index in a job array.")] = 0,
    num_shards: Annotated[int, typer.Option(min=1, help="Jobs in the array; job i takes files i mod n.")] = 1,
    records_per_shard: Annotated[int, typer.Option(min=1, help="Scenarios per Parquet shard.")] = 64,
    skip_bad: Annotated[bool, typer.Option(help="Skip bad records and list them in STORE/rejects/.")] = False,
    compression: Annotated[Compression, typer.Option(help="TFRecord compression.")] = Compression.AUTO,
    route_epsilon: Annotated[float, typer.Option(help="RDP tolerance for the SDC route [m].")] = 0.5,
    edge_epsilon: Annotated[float, typer.Option(help="RDP tolerance for road edges [m].")] = 0.5,
    max_segment_length: Annotated[float, typer.Option(help="Cut longer rectangles [m]; 0 = never.")] = 10.0,
    roadgraph_points: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="Roadgraph points per scenario: 20000 (WOMD v1.0-v1.1) or 30000 (v1.2+); points "
            "beyond it are dropped farthest from the SDC first. Default: a tf.Example's own, 30000 for "
            "Scenario protos.",
        ),
    ] = None,
    default_data: Annotated[Path, typer.Option(help="Where the embedded default data is generated.")] = DEFAULT_DATA,
) -> None:
    """Convert WOMD TFRecords (tf.Examples or Scenario protos, told apart by content) into the Parquet
    scenario store (resumable)."""
    from pipeline import ingest as stage
    from pipeline.store.ingest_jobs import IngestConfig
    from pipeline.store.segments import SegmentConfig

    segments = SegmentConfig(route_epsilon, edge_epsilon, max_segment_length)
    store = IngestConfig(sources=tuple(sources or ()), out=out, split=split, shard_index=shard_index,
                         num_shards=num_shards, records_per_shard=records_per_shard, skip_bad=skip_bad,
                         compression=compression, segments=segments, roadgraph_points=roadgraph_points)  # fmt: skip
    with _Bars() as bars:
        results = stage.run(stage.IngestStageConfig(store, workers, default_data), bars)
    typer.echo(stage.report(out, results))


@app.command()
@user_errors
def inspect(
    store: StoreArg = DEFAULT_STORE,
    per_scenario: Annotated[
        bool, typer.Option(help="One line per scenario instead (SDC, objects, roadgraph).")
    ] = False,
    split: Annotated[str | None, typer.Option(help="With --per-scenario: only this split.")] = None,
    verify: Annotated[
        bool, typer.Option(help="Also read every shard in full: page checksums, sizes and row counts.")
    ] = False,
) -> None:
    """Print counts, sizes, agent/type statistics and the manifest summary of a store."""
    from pipeline import inspect as stage

    with _Bars() as bars:
        text = stage.run(stage.InspectConfig(store, per_scenario, split, verify), bars)
    typer.echo(text)


def _render(mode: Mode, source: Path, out: Path, **options) -> None:
    from pipeline import render as stage

    device = resolve_device(options.pop("device", Device.AUTO))
    paths = stage.run(stage.RenderConfig(mode, source, out, device=device, **options))
    typer.echo(f"wrote {paths[0]}" if mode is Mode.GRID else f"wrote {len(paths)} files to {out}")


@render_app.command("scenes")
@user_errors
def render_scenes(
    store: StoreArg = DEFAULT_STORE,
    split: SplitOpt = "val",
    out: Annotated[Path, typer.Option(help="Directory for the PNGs.")] = Path("renders"),
    ids: IdsOpt = None,
    match: Annotated[str | None, typer.Option(help="Regular expression the scenario id must contain.")] = None,
    limit: LimitOpt = None,
    t: Annotated[int, typer.Option(help="Step to draw (0..90; 10 is the current step).")] = 10,
    view: Annotated[float, typer.Option(help="Half-width of the window around the SDC [m]; 0 = whole map.")] = 60.0,
) -> None:
    """One PNG per scenario: roadgraph by type, agent boxes, SDC path."""
    _render(Mode.SCENES, store, out, split=split, ids=_ids(ids), match=match, limit=limit, t=t, view=view)


@render_app.command("grid")
@user_errors
def render_grid(
    store: StoreArg = DEFAULT_STORE,
    out: Annotated[Path, typer.Option(help="The PNG to write.")] = Path("renders/grid.png"),
    split: SplitOpt = "val",
    ids: IdsOpt = None,
    group: Annotated[str, typer.Option(help="Regex whose first group names a panel's group.")] = (
        r"^synth-[a-z]+-([a-z]+)-"
    ),
    t: Annotated[int, typer.Option(help="Step to draw (0..90).")] = 10,
    view: Annotated[float, typer.Option(help="Half-width of each window [m]; 0 = whole map.")] = 60.0,
) -> None:
    """One PNG with a panel for the first scenario of each group (default: each network family)."""
    _render(Mode.GRID, store, out, split=split, ids=_ids(ids), group=group, t=t, view=view)


@render_app.command("episodes")
@user_errors
def render_episodes(
    run: Annotated[Path, typer.Argument(help="An `ecd eval` output directory.")],
    out: Annotated[Path, typer.Option(help="Directory for the pictures.")] = Path("renders/episodes"),
    ids: IdsOpt = None,
    failed: Annotated[bool, typer.Option(help="Only episodes with a collision or offroad.")] = False,
    planner: Annotated[
        str | None, typer.Option(help="Only this planner's episodes (a name, or a checkpoint's run name).")
    ] = None,
    limit: LimitOpt = None,
    format: Annotated[Format, typer.Option(help="gif (animation) or png (4 frames, 2 x 2).")] = Format.GIF,
    device: DeviceOpt = Device.AUTO,
) -> None:
    """Re-simulate episodes of an eval run and animate them (deterministic, checked against the run)."""
    _render(
        Mode.EPISODES,
        run,
        out,
        ids=_ids(ids),
        failed=failed,
        planner=planner,
        limit=limit,
        format=format,
        device=device,
    )


ShardIndexOpt = Annotated[
    int | None, typer.Option(help="This process's shard, 0..N-1 (default 0, or torchrun's RANK).")
]
NumShardsOpt = Annotated[
    int | None, typer.Option(help="Shards the scenarios are split into (default 1, or torchrun's WORLD_SIZE).")
]


@app.command("eval")
@user_errors
@config_command(records=eval_run_options)
def eval_command(cfg: EvalConfig, shard_index: ShardIndexOpt = None, num_shards: NumShardsOpt = None) -> None:
    """Closed-loop evaluation: episodes.parquet and AR/OR/CR/PR with 95 % intervals per planner and setting.

    With --num-shards N: only shard --shard-index's block of the scenarios, into OUT/shard-IIIII-of-NNNNN/
    (join them with `ecd merge eval`)."""
    from pipeline import evaluate as stage
    from pipeline.store.sharding import resolve_shard, use_local_gpu

    cfg = dataclasses.replace(cfg, shard=resolve_shard(shard_index, num_shards))
    use_local_gpu(cfg.device)
    with _Bars() as bars:
        rows = stage.run(cfg, bars)
    typer.echo(stage.report(rows, cfg.out_dir))


RunsArg = Annotated[
    list[Path],
    typer.Argument(help="`ecd eval` output directories (robustness: RUN or RUN#PLANNER in (unshifted, shifted) pairs; "
                   "sne-vs-random: one folder of runs)."),
]  # fmt: skip
ReportModeOpt = Annotated[
    ReportMode,
    typer.Option(help="compare (paired differences to a baseline), robustness (AR lost to Ego-Shifting, the first "
                 "pair the baseline), sne-vs-random (paired per K, agents and seed) or failures (first failure "
                 "kinds per intention and family, what every learned planner fails, frames)."),
]  # fmt: skip
TrainerOpt = Annotated[Trainer, typer.Option(help="sne-vs-random: whose runs (eval-TRAINER-{sne,random}-...).")]


@app.command()
@user_errors
def report(
    runs: RunsArg,
    mode: ReportModeOpt = ReportMode.COMPARE,
    baseline: Annotated[str | None, typer.Option(help="compare: planner (name or name-dynamics) to pair with.")] = None,
    trainer: TrainerOpt = Trainer.PPO,
    out: Annotated[Path | None, typer.Option(help="Also write OUT.md (and OUT.csv where the table has rows).")] = None,
    reference: Annotated[
        str | None, typer.Option(help="failures: the reference planner learned planners are held to (default: idm).")
    ] = None,
    render: Annotated[
        int, typer.Option(min=0, help="failures: frames of first failures per learned planner (0: none; --out).")
    ] = 4,
) -> None:
    """Merge evaluation runs into one table with paired differences: to a baseline, of the losses to Ego-Shifting,
    or of SNE-sampled against random subsets; or a failure report (docs/evaluation.md)."""
    from pipeline import report as stage

    typer.echo(stage.run(stage.ReportConfig(tuple(runs), mode, trainer, baseline, out, reference, render)))


@app.command()
@user_errors
@config_command(records=token_plan_options)
def tokenise(cfg: TokeniseConfig) -> None:
    """Replay logs and write tokenised Parquet shards (tokens, mask, expert action per scenario-step)."""
    from pipeline import tokenise as stage

    with _Bars() as bars:
        man = stage.run(cfg, bars)
    typer.echo(f"{stage.target(cfg)}: {man['total_rows']} samples from {man['scenarios']} scenarios in "
               f"{len(man['shards'])} shards")  # fmt: skip


train_app = typer.Typer(
    add_completion=False, rich_markup_mode="markdown", no_args_is_help=True,
    help="Train the planner: `il` (behaviour cloning) or `ppo` (from an IL checkpoint); one process or torchrun.",
)  # fmt: skip
app.add_typer(train_app, name="train")


@train_app.command("il")
@user_errors
@config_command(records=il_run_options)
def train_il(cfg: ILConfig, control: RunControl) -> None:
    """Behaviour cloning: weighted L1 on the expert's actions over tokenised log replays (docs/model.md)."""
    from pipeline import train_il as stage

    with _Bars() as bars:
        summary = stage.run(cfg, control, bars)
    typer.echo(stage.report(control.out, summary))


@train_app.command("ppo")
@user_errors
@config_command(records=ppo_run_options)
def train_ppo(cfg: PPOConfig, control: PPOControl) -> None:
    """PPO with a Beta policy in the batched simulator, from an IL checkpoint (docs/ppo.md)."""
    from pipeline import train_ppo as stage

    with _Bars() as bars:
        summary = stage.run(cfg, control, bars)
    typer.echo(stage.report(control.out, summary))


@app.command()
@user_errors
@config_command(records=embed_plan_options)
def embed(cfg: EmbedConfig, shard_index: ShardIndexOpt = None, num_shards: NumShardsOpt = None) -> None:
    """Encoder scene latents (the CLS output at t = 10) of every scenario, as Parquet shards (for SNE-Sampling).

    With --num-shards N: only shard --shard-index's block of the chunks, into OUT/shard-IIIII-of-NNNNN/
    (join them with `ecd merge embed`)."""
    from pipeline import embed as stage
    from pipeline.store.sharding import resolve_shard, use_local_gpu

    cfg = dataclasses.replace(cfg, shard=resolve_shard(shard_index, num_shards))
    use_local_gpu(cfg.device)
    with _Bars() as bars:
        manifest = stage.run(cfg, bars)
    typer.echo(stage.report_line(cfg, manifest))


MergePartsArg = Annotated[list[Path], typer.Argument(help="The shard folders (OUT/shard-IIIII-of-NNNNN), any order.")]


@merge_app.command("eval")
@user_errors
def merge_eval(
    parts: MergePartsArg,
    out: Annotated[Path, typer.Option(help="Output directory: what one `ecd eval` process writes.")],
) -> None:
    """Join the N shards of one `ecd eval --num-shards N` (checked complete and of one run) into OUT."""
    from pipeline import merge as stage

    typer.echo(stage.report_eval(stage.merge_eval(parts, out), parts, out))


@merge_app.command("embed")
@user_errors
def merge_embed(
    parts: MergePartsArg,
    out: Annotated[Path, typer.Option(help="Output directory: what one `ecd embed` process writes.")],
) -> None:
    """Join the N shards of one `ecd embed --num-shards N` (checked complete and of one run) into OUT."""
    from pipeline import merge as stage

    typer.echo(stage.report_embed(stage.merge_embed(parts, out), parts, out))


@app.command()
@user_errors
@config_command()
def sample(cfg: SampleConfig) -> None:
    """Write a subset manifest of K training scenarios (for --subset): random, or SNE-Sampling over embeddings."""
    from pipeline import sample as stage

    typer.echo(stage.report(cfg, stage.run(cfg)))


@app.command()
@user_errors
def rollout(
    store: StoreArg = DEFAULT_STORE,
    split: SplitOpt = "val",
    scenario: Annotated[str | None, typer.Option(help="Scenario id (default: the split's first).")] = None,
    planner: Annotated[str, typer.Option(help="expert, constant-velocity, idm or a checkpoint.")] = "expert",
    dynamics: Annotated[Dynamics | None, typer.Option(help="SDC dynamics (default: the planner's own).")] = None,
    agents: AgentsOpt = Agents.LOG,
    idm: IdmOpt = IdmMode.WAYMAX,
    protocol: ProtocolOpt = Protocol.FULL_EPISODE,
    out: Annotated[Path, typer.Option(help=".gif (animation) or .png (4 frames).")] = Path("renders/rollout.gif"),
    view: Annotated[float, typer.Option(min=1.0, help="Half-width of the window around the SDC [m].")] = 45.0,
    every: Annotated[int, typer.Option(min=1, help="GIF: draw every n-th step.")] = 2,
    dpi: Annotated[int, typer.Option(min=20, help="Resolution (7.2 x 5.4 inch frames).")] = 80,
    device: DeviceOpt = Device.AUTO,
) -> None:
    """Simulate one scenario in closed loop and render it (boxes, road edges, metric flags)."""
    from pipeline import rollout as stage

    cfg = stage.RolloutConfig(store, out, split, scenario, planner, dynamics, agents, idm, protocol, view, every,
                              dpi, resolve_device(device))  # fmt: skip
    typer.echo(stage.report(*stage.run(cfg)))


@app.command()
@user_errors
def quickstart(
    out: Annotated[Path, typer.Option(help="Output directory (a re-run skips the finished stages).")] = Path(
        "runs/quickstart"
    ),
    budget_minutes: Annotated[
        float, typer.Option(help="Time budget; training sizes follow it (20: about 20 minutes on 2 CPU cores).")
    ] = 20.0,
    workers: Annotated[int, typer.Option(min=1, help="Processes for data generation and ingest.")] = 2,
    device: DeviceOpt = Device.AUTO,
    slow_stage: Annotated[
        str | None,
        typer.Option(
            help="STAGE:FACTOR: that stage runs FACTOR times slower from its halfway point (a check of "
            "the re-plan, docs/quickstart.md)."
        ),
    ] = None,
) -> None:
    """The whole pipeline at smoke scale: synth, ingest, IL, embed, SNE sample, PPO, eval, report."""
    from pipeline.workflows import quickstart as stage

    cfg = stage.QuickstartConfig(out, budget_minutes, resolve_device(device), workers, slow_stage)
    page = stage.Quickstart(cfg, lambda line: typer.echo(line, err=True)).run()
    typer.echo(f"report: {page} (and {page.with_suffix('.md')})")


@app.command()
@user_errors
def migrate(
    paths: Annotated[list[Path], typer.Argument(help="Folders (or records) written by an older ecd; walked.")],
    dry_run: Annotated[bool, typer.Option(help="Say what would change; change nothing.")] = False,
) -> None:
    """Bring run folders, checkpoints and quickstarts of an older ecd to the current record formats
    (pipeline/workflows/migrate.py): what each reader refuses, naming this command."""
    from pipeline.workflows import migrate as stage

    typer.echo(stage.report(stage.run(stage.MigrateConfig(tuple(paths), dry_run)), dry_run))


@app.command()
@user_errors
def reproduce(
    store: StoreOpt = DEFAULT_STORE,
    out: Annotated[Path, typer.Option(help="Output directory (a re-run skips the finished steps).")] = Path(
        "runs/reproduce"
    ),
    preset: Annotated[str, typer.Option(help="Model size and PPO budget: paper or tiny.")] = "paper",
    gpus: Annotated[int, typer.Option(min=1, help="GPUs per training step (torchrun when > 1).")] = 1,
    ks: Annotated[str, typer.Option(help="PPO subset sizes K.")] = "100,400,3150",
    fractions: Annotated[str, typer.Option(help="IL data-fraction ablation: fractions of the training split.")] = (
        "0.1,0.25,0.5"
    ),
    seed: Annotated[int, typer.Option(help="Seed of every subset and training run.")] = 0,
    limit: Annotated[
        int | None, typer.Option(min=1, help="Shrink every step (L scenarios, one epoch, short PPO): a trial run.")
    ] = None,
    dry_run: Annotated[bool, typer.Option(help="Print the plan with compute estimates; run nothing.")] = False,
    device: DeviceOpt = Device.AUTO,
) -> None:
    """The paper's experiments as one resumable plan: IL, the data-fraction ablation, PPO on SNE and random
    subsets, evaluations, the Ego-Shifting sweep, reports."""
    from pipeline.workflows import reproduce as stage

    cfg = stage.ReproduceConfig(store, out, preset, gpus, resolve_device(device), limit, seed,
                                tuple(int_list(ks, "--ks")), tuple(float_list(fractions, "--fractions")))  # fmt: skip
    if dry_run:
        typer.echo(stage.describe(cfg))
        return
    outcome = stage.execute(cfg, lambda line: typer.echo(line, err=True))
    typer.echo(f"{cfg.out}: {len(outcome.ran)} steps run, {len(outcome.skipped)} skipped")


@bench_app.command("ingest")
@user_errors
def bench_ingest(
    source: Annotated[
        Path | None,
        typer.Option(
            help="A one-record WOMD TFRecord to replicate. Default: ../shared/data/womd/"
            "motion_data_one_example.tfrecord (tf_example) or motion_data_one_scenario.tfrecord (scenario)."
        ),
    ] = None,
    record_format: Annotated[
        RecordFormat,
        typer.Option(
            "--format",
            help="What the source holds: tf_example (copies get random poses) or scenario (copies: new ids only).",
        ),
    ] = RecordFormat.TF_EXAMPLE,
    records: Annotated[int, typer.Option(min=1, help="Records in the replicated input.")] = 200,
    workers: Annotated[str, typer.Option(help="Comma-separated worker counts to time.")] = "1,2",
    batch: Annotated[int, typer.Option(min=1, help="Loader batch size.")] = 32,
    device: DeviceOpt = Device.AUTO,
) -> None:
    """Time ingest (scenarios/s per core) and the loader (scenarios/s) on a replicated real record."""
    from pipeline.bench import ingest_bench as stage

    cfg = stage.BenchIngestConfig(source, records, tuple(int_list(workers, "--workers")), batch, resolve_device(device),
                                  record_format)  # fmt: skip
    typer.echo(stage.run(cfg))


@bench_app.command("synth")
@user_errors
def bench_synth(
    scenarios: Annotated[int, typer.Option(min=1, help="Training scenarios per timed run (val: a quarter).")] = 64,
    workers: Annotated[str, typer.Option(help="Comma-separated worker counts to time.")] = "1,2",
) -> None:
    """Time `ecd synth` end to end (scenarios/s, bytes per scenario) and per stage for each family."""
    from pipeline.bench import synth_bench as stage

    typer.echo(stage.run(stage.BenchSynthConfig(scenarios, tuple(int_list(workers, "--workers")))))


@bench_app.command("sim")
@user_errors
def bench_sim(
    store: Annotated[Path, typer.Option(help="Scenario store (default: the embedded data).")] = DEFAULT_STORE,
    split: Annotated[str, typer.Option(help="Split whose scenarios are tiled to each batch size.")] = "train",
    batch: Annotated[str, typer.Option(help="Comma-separated batch sizes B.")] = "16,64,256,1024",
    agents: Annotated[str, typer.Option(help="Comma-separated agent settings: log, reactive.")] = "log,reactive",
    slots: Annotated[str, typer.Option(help="Comma-separated object-slot counts (padded).")] = "128",
    edge_cache: Annotated[str, typer.Option(help="Comma-separated road-edge cache sizes.")] = "512",
    idm: IdmOpt = IdmMode.WAYMAX,
    device: DeviceOpt = Device.AUTO,
) -> None:
    """Simulator throughput (scenario-steps/s, object-steps/s) and peak memory per configuration."""
    from pipeline.bench import sim_bench as stage

    cfg = stage.BenchSimConfig(store, split, tuple(int_list(batch, "--batch")),
                               tuple(choice_list(agents, "--agents", [a.value for a in Agents])),
                               tuple(int_list(slots, "--slots")), tuple(int_list(edge_cache, "--edge-cache")),
                               resolve_device(device), idm)  # fmt: skip
    typer.echo(stage.run(cfg))


@bench_app.command("sample")
@user_errors
def bench_sample(
    store: StoreOpt = DEFAULT_STORE,
    split: SplitOpt = "train",
    preset: Annotated[str, typer.Option(help="Comma-separated model presets to embed with.")] = "tiny,paper",
    pools: Annotated[str, typer.Option(help="Comma-separated SNE pool sizes (synthetic latents).")] = "10000,100000",
    k: Annotated[int, typer.Option(min=1, help="Scenarios to choose.")] = 400,
    dims: Annotated[int, typer.Option(min=2, help="Synthetic latent width (paper: 256).")] = 256,
    pca: Annotated[
        PcaMode, typer.Option(help="PCA before t-SNE: as ecd sample does (above 20,000 points), off, or both.")
    ] = PcaMode.DEFAULT,
    device: DeviceOpt = Device.AUTO,
) -> None:
    """`ecd embed` scenarios/s per preset next to the loader, and SNE-Sampling time and memory per pool size."""
    from pipeline.bench import sample_bench as stage

    cfg = stage.BenchSampleConfig(store, split, tuple(split_list(preset)), tuple(int_list(pools, "--pools")), k, dims,
                                  str(resolve_device(device)), pca)  # fmt: skip
    typer.echo(stage.run(cfg))


@bench_app.command("ppo")
@user_errors
def bench_ppo(
    store: StoreOpt = DEFAULT_STORE,
    split: SplitOpt = "train",
    envs: Annotated[str, typer.Option(help="Comma-separated env counts N.")] = "64,256,1024",
    preset: Annotated[str, typer.Option(help="Comma-separated PPO presets (tiny, fast, paper).")] = "tiny,fast",
    agents: AgentsOpt = Agents.LOG,
    iterations: Annotated[int, typer.Option(min=2, help="Iterations per N (the first is a warm-up).")] = 4,
    init: Annotated[Path | None, typer.Option(help="IL checkpoint (default: an untrained model).")] = None,
    slots: Annotated[str, typer.Option(help="Object-slot counts of the memory table.")] = "32,64,128,256",
    critic: Annotated[Critic | None, typer.Option(help="The value's encoder (default: each preset's).")] = None,
    epochs: Annotated[int | None, typer.Option(min=1, help="Passes over each rollout (default: the preset's).")] = None,
    minibatch_size: Annotated[
        int | None, typer.Option(min=1, help="Samples per optimiser step (default: the preset's).")
    ] = None,
    device: DeviceOpt = Device.AUTO,
) -> None:
    """PPO env-steps/s end to end (rollout + update) next to the simulator alone, per preset and env count."""
    from pipeline.bench import ppo_bench as stage
    from pipeline.training.ppo_config import PRESETS

    presets = tuple(split_list(preset))
    bad = [p for p in presets if p not in PRESETS]
    if bad or not presets:
        raise UserError(f"--preset: unknown preset {bad[0] if bad else ''!r}; expected {', '.join(PRESETS)}")
    cfg = stage.BenchPPOConfig(store, split, tuple(int_list(envs, "--envs")), presets, str(agents),
                               resolve_device(device), iterations, init, tuple(int_list(slots, "--slots")),
                               str(critic) if critic else None, epochs, minibatch_size)  # fmt: skip
    typer.echo(stage.run(cfg))


@bench_app.command("model")
@user_errors
def bench_model(
    store: StoreOpt = DEFAULT_STORE,
    split: Annotated[str, typer.Option(help="Split to tokenise and train on.")] = "train",
    batch: Annotated[int, typer.Option(min=1, help="Scenarios for the online tokeniser.")] = 256,
    preset: Annotated[str, typer.Option(help="Comma-separated model presets.")] = "tiny,paper",
    train_batch: Annotated[str, typer.Option(help="Comma-separated training batch sizes.")] = "256,1024",
    device: DeviceOpt = Device.AUTO,
) -> None:
    """Tokeniser (online, offline) and IL training throughput."""
    from pipeline.bench import model_bench as stage

    cfg = stage.BenchModelConfig(store, split, batch, tuple(split_list(preset)),
                                 tuple(int_list(train_batch, "--train-batch")), resolve_device(device))  # fmt: skip
    typer.echo(stage.run(cfg))


@bench_app.command("scale")
@user_errors
def bench_scale(
    out: Annotated[Path, typer.Option(help="Work and results folder (a re-run skips finished stages).")] = Path(
        "runs/bench-scale"
    ),
    sizes: Annotated[str, typer.Option(help="Comma-separated store sizes (scenarios).")] = "2000,5000,20000",
    workers: Annotated[str, typer.Option(help="Comma-separated ingest worker counts.")] = "1,2",
    preset: Annotated[str, typer.Option(help="Model preset of the IL epoch.")] = "tiny",
    batch_size: Annotated[int, typer.Option(min=1, help="IL samples per step.")] = 3000,
    agents: Annotated[str, typer.Option(help="Evaluation agents: log or reactive.")] = "reactive",
    keep_input: Annotated[bool, typer.Option(help="Keep the replicated TFRecords.")] = False,
) -> None:
    """Ingest, tokenise, one streaming IL epoch and evaluation at growing store sizes: time and peak memory."""
    from pipeline.bench import scale_bench as stage

    cfg = stage.BenchScaleConfig(out, tuple(int_list(sizes, "--sizes")), tuple(int_list(workers, "--workers")),
                                 preset=preset, batch_size=batch_size, agents=agents,
                                 keep_input=keep_input)  # fmt: skip
    typer.echo(stage.run(cfg))


if __name__ == "__main__":
    app()
