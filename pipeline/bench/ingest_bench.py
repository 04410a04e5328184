"""`ecd bench ingest`: ingest and loader throughput on a real WOMD record replicated N times.

--format tf_example (the default) decodes the tf.Example sample and re-encodes each copy with its
own id and a random pose (`moved`); --format scenario copies the Scenario-proto sample at the wire
level, each copy the original record with only its scenario_id (top-level field 5) replaced: the
poses stay (a Scenario is not re-encoded: ecd writes no Scenario protos).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.store.ingest_jobs import IngestConfig
from pipeline.store.ingest_jobs import run as ingest_split
from pipeline.store.loader import ScenarioStore
from pipeline.util.input_error import InputError
from pipeline.util.stage_choices import RecordFormat
from pipeline.womd.example_proto import ExampleDecodeError, _len_field, read_varint
from pipeline.womd.features import WomdScenario, decode_scenario, encode_scenario, fallback_scenario_id
from pipeline.womd.scenario_proto import is_scenario_proto
from pipeline.womd.tfrecord import TFRecordWriter, iter_records


def moved(s: WomdScenario, theta: float, dx: float, dy: float) -> WomdScenario:
    """The same scenario rotated by theta [rad] about the origin and shifted by (dx, dy) [m].

    Only valid entries move (padding keeps its values, as in real files), so copies are as
    distinct to the compressor as different scenarios while every value stays realistic.
    """
    c, sn = np.float32(np.cos(theta)), np.float32(np.sin(theta))

    def rot(x, y, valid, shift=True):
        xr = np.where(valid, c * x - sn * y + (dx if shift else 0), x).astype(np.float32)
        yr = np.where(valid, sn * x + c * y + (dy if shift else 0), y).astype(np.float32)
        return xr, yr

    tracks = dict(s.tracks)
    tracks["x"], tracks["y"] = rot(s.tracks["x"], s.tracks["y"], s.valid)
    tracks["velocity_x"], tracks["velocity_y"] = rot(s.tracks["velocity_x"], s.tracks["velocity_y"], s.valid, False)
    for name in ("bbox_yaw", "vel_yaw"):
        tracks[name] = np.where(s.valid, s.tracks[name] + np.float32(theta), s.tracks[name]).astype(np.float32)
    rg_xyz, rg_dir = s.rg_xyz.copy(), s.rg_dir.copy()
    rg_xyz[:, 0], rg_xyz[:, 1] = rot(s.rg_xyz[:, 0], s.rg_xyz[:, 1], s.rg_valid)
    rg_dir[:, 0], rg_dir[:, 1] = rot(s.rg_dir[:, 0], s.rg_dir[:, 1], s.rg_valid, False)
    tl = None
    if s.tl is not None:
        tl = dict(s.tl)
        tl["x"], tl["y"] = rot(s.tl["x"], s.tl["y"], s.tl["valid"] == 1)
    return dataclasses.replace(s, tracks=tracks, rg_xyz=rg_xyz, rg_dir=rg_dir, tl=tl)


SCENARIO_ID_FIELD = 5  # Scenario.scenario_id (string)
_ID_TAG = SCENARIO_ID_FIELD << 3 | 2  # length-delimited
_WIRE_SIZE = {1: 8, 5: 4}  # fixed64, fixed32


def _top_level_fields(buf: bytes) -> list[tuple[int, int, int]]:
    """(tag, start, end) of each top-level field of a message, tag bytes included, in record order."""
    fields, pos = [], 0
    while pos < len(buf):
        start = pos
        tag, pos = read_varint(buf, pos)
        wire = tag & 7
        if wire == 0:
            _, pos = read_varint(buf, pos)
        elif wire == 2:
            length, pos = read_varint(buf, pos)
            pos += length
        elif wire in _WIRE_SIZE:
            pos += _WIRE_SIZE[wire]
        else:
            raise ExampleDecodeError(f"unsupported wire type {wire} for field {tag >> 3}")
        if pos > len(buf):
            raise ExampleDecodeError(f"field {tag >> 3} runs past the record")
        fields.append((tag, start, pos))
    return fields


def scenario_id_template(record: bytes, fallback_id: str) -> tuple[bytes, bytes, str]:
    """(the record's top-level fields before its first scenario_id, those after it, the id) of a
    Scenario proto: every field but scenario_id, bytes unchanged and in order, around the place
    where one new scenario_id goes (the end when it has none; then the id is `fallback_id`)."""
    try:
        fields = _top_level_fields(record)
    except ExampleDecodeError as exc:
        raise InputError(f"record is not a well-formed Scenario proto ({exc})") from None
    ids = [start for tag, start, _ in fields if tag == _ID_TAG]
    at = next((i for i, (tag, _, _) in enumerate(fields) if tag == _ID_TAG), len(fields))
    head = b"".join(record[a:b] for _, a, b in fields[:at])
    tail = b"".join(record[a:b] for tag, a, b in fields[at:] if tag != _ID_TAG)
    scenario_id = fallback_id
    if ids:  # protobuf: the last one counts
        _, pos = read_varint(record, ids[-1])  # its tag
        length, pos = read_varint(record, pos)
        try:
            scenario_id = record[pos : pos + length].decode("utf-8")
        except UnicodeDecodeError:
            raise InputError("scenario id is not UTF-8", feature="scenario_id") from None
    return head, tail, scenario_id


def with_scenario_id(head: bytes, tail: bytes, scenario_id: str) -> bytes:
    """A Scenario record from `scenario_id_template`'s parts with `scenario_id` written once between them."""
    return head + _len_field(SCENARIO_ID_FIELD, scenario_id.encode("utf-8")) + tail


def _first_record(source: Path) -> bytes:
    if not source.is_file():
        raise InputError(f"{source}: benchmark source not found (pass --source)")
    first = next(iter(iter_records(source)), None)
    if first is None:
        raise InputError(f"{source}: no records")
    return first[1]


def replicate_scenario(source: Path, records: int, out: Path) -> Path:
    """Write `records` copies of the first record of `source`, a Scenario proto, the k-th with scenario_id
    `<id>-<k:05d>` and every other field's bytes as they were (poses included: module docstring)."""
    record = _first_record(source)
    if not is_scenario_proto(record):
        raise InputError(f"{source}: its first record is not a Scenario proto (a tf.Example? use --format tf_example)")
    head, tail, base = scenario_id_template(record, fallback_scenario_id(source, 0))
    with TFRecordWriter(out) as w:
        for k in range(records):
            w.write(with_scenario_id(head, tail, f"{base}-{k:05d}"))
    return out


def replicate(
    source: Path, records: int, out: Path, seed: int = 0, record_format: RecordFormat | str = RecordFormat.TF_EXAMPLE
) -> Path:
    """Write `records` copies of the first record of `source`, each with its own scenario id and
    a random pose (`moved`), so that the store size is not flattered by identical rows; a Scenario
    proto source (record_format "scenario"): `replicate_scenario`, ids only."""
    if RecordFormat(record_format) is RecordFormat.SCENARIO:
        return replicate_scenario(source, records, out)
    record = _first_record(source)
    if is_scenario_proto(record):
        raise InputError(f"{source}: its first record is a Scenario proto, not a tf.Example (use --format scenario)")
    base = decode_scenario(record, fallback_scenario_id(source, 0))
    rng = np.random.default_rng(seed)
    with TFRecordWriter(out) as w:
        for k in range(records):
            theta, dx, dy = rng.uniform(-np.pi, np.pi), *rng.uniform(-5000, 5000, 2)
            copy = moved(base, theta, dx, dy)
            w.write(encode_scenario(dataclasses.replace(copy, scenario_id=f"{base.scenario_id}-{k:05d}")))
    return out


def run_bench(
    source: Path,
    records: int,
    worker_counts: list[int],
    batch: int,
    device: str,
    passes: int = 5,
    record_format: RecordFormat | str = RecordFormat.TF_EXAMPLE,
) -> str:
    """Run the benchmark and return a Markdown report."""
    record_format = RecordFormat(record_format)
    copies = (
        "ids changed, poses not: a Scenario is not re-encoded"
        if record_format is RecordFormat.SCENARIO
        else "each its own id and a random pose"
    )
    lines = [
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"torch {torch.__version__}; loader device {device}",
        f"input: {records} copies of {source.name} ({copies})",
        "",
        "| stage | format | workers | scenarios | seconds | scenarios/s | scenarios/s/core | store / TFRecord bytes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory(prefix="ecd-bench-") as tmp:
        tfrecord = replicate(source, records, Path(tmp) / "bench.tfrecord", record_format=record_format)
        input_bytes = tfrecord.stat().st_size
        store = None
        for workers in worker_counts:
            store = Path(tmp) / f"store-w{workers}"
            cfg = IngestConfig(sources=(str(tfrecord),), out=store, records_per_shard=16)
            t0 = time.perf_counter()
            result = ingest_split(cfg, workers=workers)
            dt = time.perf_counter() - t0
            rate = result.num_scenarios / dt
            lines.append(
                f"| ingest | {record_format} | {workers} | {result.num_scenarios} | {dt:.2f} | {rate:.1f} | "
                f"{rate / workers:.1f} | {result.store_bytes / input_bytes:.3f} |"
            )
        assert store is not None
        ids = ScenarioStore(store).ids("train")
        for label, shuffle in (("load (store order)", False), ("load (shuffled)", True)):
            rates = []
            for rep in range(passes):
                reader = ScenarioStore(store)  # cold cache: every pass reads and decodes the shards again
                t0 = time.perf_counter()
                n = 0
                for scenario in reader.batches("train", batch, device=device, ids=ids, shuffle=shuffle, seed=rep):
                    n += scenario.batch_size
                if device == "cuda":
                    torch.cuda.synchronize()
                rates.append(n / (time.perf_counter() - t0))
            rate = float(np.median(rates))
            lines.append(
                f"| {label}, batch {batch} (median of {passes} passes) | {record_format} | 2 threads | {n} | "
                f"{n / rate:.2f} | {rate:.1f} | {rate / 2:.1f} | |"
            )
    return "\n".join(lines)


DEFAULT_SOURCES = {
    RecordFormat.TF_EXAMPLE: Path("../shared/data/womd/motion_data_one_example.tfrecord"),
    RecordFormat.SCENARIO: Path("../shared/data/womd/motion_data_one_scenario.tfrecord"),
}
DEFAULT_SOURCE = DEFAULT_SOURCES[RecordFormat.TF_EXAMPLE]


@dataclass(frozen=True)
class BenchIngestConfig:
    source: Path | None = None  # a one-record WOMD TFRecord to replicate; None: DEFAULT_SOURCES[format]
    records: int = 200
    workers: tuple[int, ...] = (1, 2)  # worker counts to time
    batch: int = 32  # loader batch size
    device: str = "cpu"  # loader target device
    format: RecordFormat = RecordFormat.TF_EXAMPLE  # what the source holds, and how it is replicated
    passes: int = 5  # loader passes (the median is reported)

    @property
    def resolved_source(self) -> Path:
        return DEFAULT_SOURCES[RecordFormat(self.format)] if self.source is None else Path(self.source)


def run(cfg: BenchIngestConfig) -> str:
    """The benchmark's Markdown table."""
    return run_bench(cfg.resolved_source, cfg.records, list(cfg.workers), cfg.batch, cfg.device, cfg.passes,
                     cfg.format)  # fmt: skip
