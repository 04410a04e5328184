"""Streaming IL samples from token shards: memory bounded by a shuffle buffer, not by the data set.

The in-memory loader (`pipeline.tokens.shards.load_shards`) holds every sample (5.3 kB each: WOMD's
training set would need ~200 GB). `TokenStream` instead reads each rank's shards lazily, one
Parquet record batch at a time, through a shuffle buffer of `buffer` samples:

- Every epoch draws a seeded permutation of the shards; rank r of W takes shards r, r + W, ... of
  it, so ranks never read the same shard.
- A batch is `batch` samples drawn at random from the buffer; their slots are refilled from the
  stream. Peak memory: the buffer, one record batch and one training batch.
- Every rank takes the same number of steps per epoch: the smallest rank's rows // batch (known
  from the token manifest, so all ranks agree without talking). The rest of an epoch's rows are
  dropped; a later epoch's permutation drops other rows.
- Deterministic in (seed, epoch, rank): a run resumed mid-epoch replays the stream to its step
  (reading, not training) and continues with the same batches.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from model.tokens import TOKEN_WIDTH
from pipeline.util.input_error import InputError

READ_ROWS = 1024  # rows per Parquet record batch read


@dataclass(frozen=True)
class StreamPlan:
    """Which shards each rank reads in an epoch, and how many steps every rank takes."""

    shards: tuple[str, ...]
    rows: tuple[int, ...]
    world: int
    batch: int
    seed: int

    def __post_init__(self) -> None:
        if len(self.shards) < self.world:
            raise InputError(f"{len(self.shards)} token shards are too few for {self.world} processes "
                             "(each reads its own shards); tokenise with a smaller --chunk")  # fmt: skip

    def assignment(self, epoch: int) -> list[list[int]]:
        """Shard indices per rank for `epoch`."""
        g = np.random.default_rng([self.seed, epoch, 7])
        order = g.permutation(len(self.shards))
        return [order[r :: self.world].tolist() for r in range(self.world)]

    def steps(self, epoch: int) -> int:
        per_rank = [sum(self.rows[i] for i in shards) for shards in self.assignment(epoch)]
        return min(per_rank) // self.batch

    def total_steps(self, epochs: int) -> int:
        return sum(self.steps(e) for e in range(epochs))


def _read(path: Path, layout_tokens: int) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(tokens (n, N, W) float32, mask (n, N) bool, action (n, d) float32) record batch by record batch."""
    try:
        f = pq.ParquetFile(path, page_checksum_verification=True)
        for rb in f.iter_batches(batch_size=READ_ROWS, columns=["tokens", "mask", "action"]):
            n = rb.num_rows
            tokens = rb.column(0).flatten().to_numpy().reshape(n, layout_tokens, TOKEN_WIDTH)
            mask = rb.column(1).flatten().to_numpy(zero_copy_only=False).reshape(n, layout_tokens)
            action = rb.column(2).flatten().to_numpy().reshape(n, -1)
            yield tokens.astype(np.float32, copy=False), mask.astype(bool, copy=False), action.astype(np.float32)
    except InputError:
        raise
    except Exception as exc:  # any Parquet failure: a bad (truncated, foreign) file
        raise InputError(f"{path}: unreadable token shard ({str(exc).splitlines()[0]})") from None


class TokenStream:
    """One rank's batches for one epoch (module docstring)."""

    def __init__(self, directory: Path, plan: StreamPlan, num_tokens: int, rank: int, epoch: int, buffer: int) -> None:
        if buffer < plan.batch:
            raise InputError(f"--shuffle-buffer ({buffer}) must hold at least one batch ({plan.batch})")
        self.directory, self.plan, self.num_tokens = Path(directory), plan, num_tokens
        self.files = [self.directory / plan.shards[i] for i in plan.assignment(epoch)[rank]]
        self.steps = plan.steps(epoch)
        self.capacity = buffer
        seed = int(np.random.default_rng([plan.seed, epoch, rank]).integers(2**62))
        self.generator = torch.Generator().manual_seed(seed)
        self.peak_rows = 0  # most samples held at once (buffer + pending record batch), for tests and benchmarks

    def _rows(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        for path in self.files:
            yield from _read(path, self.num_tokens)

    def batches(self, skip: int = 0) -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """(tokens (B, N, W), mask (B, N), action (B, d)) for steps skip..steps-1 of the epoch."""
        source = self._rows()
        pending: list[np.ndarray] | None = None  # the unread rest of the current record batch
        buf: list[torch.Tensor] = []
        size = 0

        def take(n: int) -> list[np.ndarray] | None:
            """Up to n rows from the stream (None when it has ended)."""
            nonlocal pending
            parts: list[list[np.ndarray]] = []
            got = 0
            while got < n:
                if pending is None or len(pending[0]) == 0:
                    pending = next(source, None)
                    if pending is None:
                        break
                    self.peak_rows = max(self.peak_rows, size + len(pending[0]))
                k = min(n - got, len(pending[0]))
                parts.append([a[:k] for a in pending])
                pending = [a[k:] for a in pending]
                got += k
            if not parts:
                return None
            return [np.concatenate([p[j] for p in parts]) for j in range(3)]

        first = take(self.capacity)
        if first is None:
            return
        buf = [torch.from_numpy(np.ascontiguousarray(a)) for a in first]
        size = len(buf[0])
        self.peak_rows = max(self.peak_rows, size)
        b = self.plan.batch
        for step in range(self.steps):
            if size < b:
                raise InputError(f"{self.directory}: fewer token rows than the manifest says (step {step})")
            pick = torch.randperm(size, generator=self.generator)[:b]
            out = [t[pick].clone() for t in buf] if step >= skip else None
            refill = take(b)
            got = 0 if refill is None else len(refill[0])
            if got:
                slots = pick[:got]
                for t, new in zip(buf, refill, strict=True):
                    t[slots] = torch.from_numpy(np.ascontiguousarray(new))
            if got < b:  # the stream has ended: drop the unfilled picked slots
                keep = torch.ones(size, dtype=torch.bool)
                keep[pick[got:]] = False
                buf = [t[keep] for t in buf]
                size = len(buf[0])
            if out is not None:
                yield out[0], out[1], out[2]
