"""`ecd`: the command-line shell. Each command builds a config and calls one pipeline function.

User errors (bad data, bad options, missing stores) print one line `error: ...` and exit 2.
"""

from __future__ import annotations

import functools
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
# Embedded default data: (split, file, scenario count, seed).
DEFAULT_SPLITS = (("train", "train.tfrecord", 48, 1), ("val", "val.tfrecord", 16, 2))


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


def _progress(description: str):
    """A rich progress bar callback `update(done, total)` (quiet when stderr is not a terminal)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    bar = Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                   TimeRemainingColumn(), transient=False, disable=not sys.stderr.isatty())  # fmt: skip
    task = bar.add_task(description, total=None)

    def update(done: int, total: int) -> None:
        bar.update(task, completed=done, total=total)

    return bar, update


def ensure_default_data(data_dir: Path) -> list[tuple[str, Path]]:
    """The embedded default TFRecords (generated on first use), as (split, path) pairs."""
    from pipeline.procedural import write_scenarios

    out = []
    for split, name, count, seed in DEFAULT_SPLITS:
        path = data_dir / name
        if not path.is_file():
            write_scenarios(path, count, seed, prefix=f"default-{split}")
        out.append((split, path))
    return out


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
