"""Numbered Parquet shards written one at a time, atomically: what tokenise and embed write, and
what lets an interrupted writer resume (a shard that exists is complete)."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq

from pipeline.util.atomic import atomic_path
from pipeline.util.progress import Progress, report


def write_shards(
    out: Path, chunks: list[list[str]], make_table, progress: Progress | None, label: str, first: int = 0
) -> list[int]:
    """OUT/part-NNNNN.parquet for every chunk of ids (make_table(ids) -> pa.Table), numbered from
    `first`, each written atomically; shards already there are kept (a resume). Returns every
    shard's row count."""
    rows = []
    for k, part_ids in enumerate(chunks):
        path = out / f"part-{first + k:05d}.parquet"
        if not path.is_file():
            table = make_table(part_ids)
            with atomic_path(path) as tmp:
                pq.write_table(table, tmp, compression="zstd", write_page_checksum=True)
        rows.append(pq.read_metadata(path).num_rows)
        report(progress, label, k + 1, len(chunks))
    return rows
