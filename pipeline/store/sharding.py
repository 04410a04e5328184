"""Sharded `ecd eval` / `ecd embed`: which scenarios shard I of N takes, where it writes, and the
checks `ecd merge` makes before it joins the parts.

Shard I of N takes a contiguous block of the ordered id list the single run would use, cut at
that run's own blocks (eval: its batches of --batch scenarios; embed: its chunks of --chunk), so
every shard processes exactly the batches the single run processes and concatenating the parts
in shard order gives the single run's rows, in its order, bit for bit. Block k of the B blocks
belongs to shard floor(k · N / B): shard sizes differ by at most one block.

A shard writes into OUT/shard-IIIII-of-NNNNN/ (OUT itself when N = 1: today's single run), a
complete output of the stage over its scenarios, whose config records the shard and the
fingerprint of the whole run it is part of.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from pipeline.util.device import torchrun_rank
from pipeline.util.input_error import InputError


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


@dataclass(frozen=True)
class Shard:
    index: int = 0
    count: int = 1

    @property
    def whole(self) -> bool:
        """The single run: no shard folder, nothing recorded."""
        return self.count == 1

    @property
    def name(self) -> str:
        return f"shard-{self.index:05d}-of-{self.count:05d}"

    def out_dir(self, out: Path) -> Path:
        return Path(out) if self.whole else Path(out) / self.name

    def describe(self) -> str:
        return f"shard {self.index} of {self.count}"

    def blocks(self, n_blocks: int, what: str) -> range:
        """The blocks [first, stop) of n_blocks that this shard takes (refused when some shard gets none)."""
        if self.count > n_blocks:
            raise InputError(f"--num-shards {self.count}: more shards than the {n_blocks} {what} to split")
        return range(_ceil_div(self.index * n_blocks, self.count), _ceil_div((self.index + 1) * n_blocks, self.count))

    def span(self, n: int, block: int, what: str) -> range:
        """The positions [start, stop) of n ordered ids that this shard takes, cut at multiples of `block`."""
        b = self.blocks(_ceil_div(n, block), what)
        return range(b.start * block, min(b.stop * block, n))

    def record(self, span: range, total: int, run_fingerprint: str, **extra) -> dict:
        """What a shard's config records about its place in the whole run."""
        return {"index": self.index, "count": self.count, "start": span.start, "stop": span.stop,
                "scenarios_total": total, "run_fingerprint": run_fingerprint, **extra}  # fmt: skip


WHOLE = Shard()  # the single run: every scenario, into OUT itself


def resolve_shard(index: int | None, count: int | None) -> Shard:
    """--shard-index/--num-shards; without --shard-index under torchrun: RANK of WORLD_SIZE."""
    if index is None:
        launched = torchrun_rank()
        if launched is not None:
            index, world = launched
            count = world if count is None else count
        elif count is not None and count > 1:
            raise InputError(f"--num-shards {count}: give --shard-index too (0..{count - 1}), or launch with torchrun")
    index, count = 0 if index is None else index, 1 if count is None else count
    if count < 1:
        raise InputError(f"--num-shards {count}: must be at least 1")
    if not 0 <= index < count:
        raise InputError(f"--shard-index {index}: out of range for --num-shards {count} (0..{count - 1})")
    return Shard(index, count)


def use_local_gpu(device: str) -> None:
    """Under torchrun with --device cuda: this process's GPU (LOCAL_RANK, modulo the GPUs there) becomes
    the current one, as the trainers' init_distributed does; "cuda" stays the recorded device name."""
    if device == "cuda" and torchrun_rank() is not None:
        import torch

        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")) % torch.cuda.device_count())


@dataclass(frozen=True)
class Part:
    """One shard's output folder as `ecd merge` reads it: its config (or plan) and shard record."""

    path: Path
    config: dict
    shard: dict


def order_parts(parts: list[Part], ignore: frozenset[str], what: str) -> list[Part]:
    """The parts in shard order, checked to be the complete set 0..N-1 of one run: the same shard
    count, run fingerprint (configuration, ids, store) and everything else of their configs but
    the keys in `ignore` (code version, batch, device included); their spans tile the whole run."""
    if not parts:
        raise InputError(f"merge: no {what} parts given")
    first = parts[0]
    count = first.shard["count"]
    by_index: dict[int, Part] = {}
    for p in parts:
        if p.shard["count"] != count:
            raise InputError(f"{p.path}: shard {p.shard['index']} of {p.shard['count']}, but {first.path} is one of "
                             f"{count}; parts must come from one run")  # fmt: skip
        same = {k: v for k, v in first.shard.items() if k not in ("index", "start", "stop")}
        for key in sorted(set(first.config) | set(p.config)):
            if key not in ignore and first.config.get(key) != p.config.get(key):
                raise InputError(f"{p.path}: its {key!r} differs from {first.path}'s; parts must come from one run")
        for key, value in same.items():
            if p.shard.get(key) != value:
                raise InputError(f"{p.path}: its shard {key!r} differs from {first.path}'s; parts must come from one "
                                 "run")  # fmt: skip
        i = p.shard["index"]
        if i in by_index:
            raise InputError(f"{p.path}: shard {i} of {count} given twice (also {by_index[i].path})")
        by_index[i] = p
    missing = [i for i in range(count) if i not in by_index]
    if missing:
        names = ", ".join(Shard(i, count).name for i in missing)
        raise InputError(f"merge: incomplete {what}: missing {names} (given {len(by_index)} of {count} shards)")
    ordered = [by_index[i] for i in range(count)]
    stop = 0
    for p in ordered:
        if p.shard["start"] != stop:
            raise InputError(f"{p.path}: starts at scenario {p.shard['start']}, expected {stop}")
        stop = p.shard["stop"]
    if stop != first.shard["scenarios_total"]:
        raise InputError(f"merge: the shards cover {stop} of {first.shard['scenarios_total']} scenarios")
    return ordered
