"""The embeddings format (`ecd embed` output): Parquet shards of (scenario id, latent vector,
network family, intention class) and a manifest written last; reading it back checked."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.util.input_error import InputError

FORMAT = "ecd-embeddings"


def embedding_schema(dims: int) -> pa.Schema:
    return pa.schema([
        ("scenario_id", pa.string()), ("vector", pa.list_(pa.float32(), dims)),
        ("family", pa.string()), ("intention", pa.string()),
    ])  # fmt: skip


def shard_dims(path: Path) -> int:
    return pq.read_schema(path).field("vector").type.list_size


@dataclass(frozen=True)
class Embeddings:
    ids: list[str]
    vectors: np.ndarray  # (N, dims) float32
    family: list[str | None]
    intention: list[str]
    manifest: dict


def read_embeddings(path: Path) -> Embeddings:
    """All embeddings of an `ecd embed` output directory (checked: complete, readable, finite)."""
    path = Path(path)
    man = path / "manifest.json"
    if not man.is_file():
        raise InputError(f"{path}: no embeddings (manifest.json missing; run `ecd embed`)")
    try:
        manifest = json.loads(man.read_text())
    except ValueError:
        raise InputError(f"{man}: not JSON") from None
    if manifest.get("format") != FORMAT:
        raise InputError(f"{man}: not an ecd embeddings manifest")
    tables = []
    for name in manifest["shards"]:
        file = path / name
        try:
            tables.append(pq.read_table(file, page_checksum_verification=True))
        except Exception as exc:  # a truncated or foreign file
            raise InputError(f"{file}: unreadable embedding shard ({str(exc).splitlines()[0]})") from None
    table = pa.concat_tables(tables)
    vectors = table.column("vector").combine_chunks().values.to_numpy().reshape(table.num_rows, -1)
    ids = table.column("scenario_id").to_pylist()
    bad = ~np.isfinite(vectors).all(axis=1)
    if bad.any():
        raise InputError(f"{path}: scenario {ids[int(np.argmax(bad))]!r}: non-finite latent (field 'vector')")
    return Embeddings(ids, vectors.astype(np.float32), table.column("family").to_pylist(),
                      table.column("intention").to_pylist(), manifest)  # fmt: skip
