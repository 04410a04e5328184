"""What both trainers (IL, PPO) share: the process group, weight digests, CSV logs, RNG states,
RUN/best's metric, which arrival metric a validation row carries, and the run's ending
(`finish_run`: RUN/ranks/rank-K.json and RUN/summary.json)."""

from __future__ import annotations

import csv
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from pipeline.util.atomic import atomic_path, write_json_atomic
from pipeline.util.device import torchrun_rank
from sim.choices import Protocol
from sim.protocol import primary


@dataclass
class Dist:
    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()


def init_distributed(device: str) -> Dist:
    """One process, or the process group torchrun describes in the environment."""
    launched = torchrun_rank()
    if launched is None:
        return Dist(0, 1, torch.device(device))
    (rank, world), local = launched, int(os.environ.get("LOCAL_RANK", "0"))
    if device == "cuda":
        torch.cuda.set_device(local)
        dev = torch.device("cuda", local)
    else:
        dev = torch.device("cpu")
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if device == "cuda" else "gloo")
    return Dist(rank, world, dev)


def weight_digest(model: nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def finish_run(out: Path, dist: Dist, module: nn.Module, summary: dict) -> dict:
    """End a training run on every rank: its weight digest into RUN/ranks/rank-K.json (identical
    across ranks), then on rank 0 RUN/summary.json: `summary` with the digest (weights_sha256) and
    the last validation row. Returns that summary (without the validation row off rank 0)."""
    digest = weight_digest(module)
    (out / "ranks").mkdir(parents=True, exist_ok=True)
    write_json_atomic(
        out / "ranks" / f"rank-{dist.rank}.json", {"rank": dist.rank, "world": dist.world, "sha256": digest}
    )
    summary = {**summary, "weights_sha256": digest}
    if dist.main:
        if rows := read_rows(out / "validation.csv"):
            summary["validation"] = rows[-1]
        write_json_atomic(out / "summary.json", summary)
    dist.barrier()
    return summary


def append_csv(path: Path, rows: list[dict]) -> None:
    new = not path.is_file()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        if new:
            w.writeheader()
        w.writerows(rows)


def best_validation(run: Path, metric: str) -> float:
    """Validation `metric` (the protocol's AR) of RUN/best (-1 if none yet)."""
    path = run / "best" / "config.json"
    return float(json.loads(path.read_text())["validation"][metric]) if path.is_file() else -1.0


def truncate_csv(path: Path, last_step: int, column: str = "step") -> None:
    """Keep the rows whose `column` is <= last_step (atomically)."""
    if not path.is_file():
        return
    rows = list(csv.DictReader(path.open()))
    keep = [r for r in rows if int(r[column]) <= last_step]
    if len(keep) == len(rows):
        return
    with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(keep)


def rng_states(device: torch.device) -> dict:
    """The global torch RNG states (dropout draws from them) as tensors (weights_only-loadable)."""
    states = {"cpu": torch.get_rng_state()}
    if device.type == "cuda":
        states["cuda"] = torch.cuda.get_rng_state(device)
    return states


def set_rng_states(states: dict | None, device: torch.device) -> None:
    if not states:
        return
    torch.set_rng_state(states["cpu"])
    if device.type == "cuda" and "cuda" in states:
        torch.cuda.set_rng_state(states["cuda"], device)


def read_rows(path: Path) -> list[dict]:
    """The rows of a CSV log (none if it does not exist yet)."""
    return list(csv.DictReader(path.open())) if path.is_file() else []


def arrival_key(row: dict) -> str:
    """The arrival metric a validation row carries: AR[95:75] (full-episode) or AR (end-at-arrival)."""
    return next(m.name for m in (primary(p) for p in Protocol) if m.name in row)


def report_line(out: Path, done: str, summary: dict) -> str:
    """The line a trainer prints at the end: what was done, the seconds, the last validation's AR, OR, CR."""
    val = summary.get("validation")
    tail = ""
    if val:
        arrival = arrival_key(val)
        tail = (f"; validation {arrival} {float(val[arrival]):.1f} %, OR {float(val['OR']):.1f} %, "
                f"CR {float(val['CR']):.1f} %")  # fmt: skip
    return f"{out}: {done} in {summary['seconds']:.0f} s{tail}"
