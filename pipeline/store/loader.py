"""Store -> padded, masked torch tensors (`sim.scenario.Scenario`), in batches, on a device.

Rows are read with pyarrow (only the columns the tensors need); list columns are turned into
padded arrays with one vectorised scatter per column, no Python loop over scenarios.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict, deque
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch

from pipeline.store.blob import decode_blob_column
from pipeline.store.ingest_jobs import read_manifest
from pipeline.store.schema import BLOB_DTYPES, SCHEMA, SCHEMA_VERSION
from pipeline.util.input_error import InputError
from sim.dynamics import wrap_angle
from sim.scenario import ObjectMeta, RectSegments, RoadGraph, Scenario, TrafficLights, Trajectory

_TRAJ = ("traj_x", "traj_y", "traj_z", "traj_bbox_yaw", "traj_velocity_x", "traj_velocity_y", "traj_valid")
_OBJ = ("object_id", "object_type", "is_sdc", "tracks_to_predict", "objects_of_interest")
_RG = ("rg_xyz", "rg_dir", "rg_type", "rg_id", "rg_valid")
_TL = ("tl_state", "tl_x", "tl_y", "tl_z", "tl_id", "tl_valid")
_SEG = ("x", "y", "width", "length", "yaw")
LOAD_COLUMNS = (
    ("scenario_id", "num_objects", "num_steps", "num_traffic_lights", "num_roadgraph_points", "sdc_index")
    + _TRAJ + _OBJ + ("object_dims",) + _RG + _TL
    + tuple(f"route_seg_{n}" for n in _SEG) + ("route_seg_index",)
    + tuple(f"edge_seg_{n}" for n in _SEG) + ("edge_seg_index",)
)  # fmt: skip


def padded_list(col: pa.ChunkedArray | pa.Array, width: int | None = None, fill=0) -> tuple[np.ndarray, np.ndarray]:
    """List column (B rows) -> (values (B, W), mask (B, W)); W = max row length unless given."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if arr.null_count:
        arr = pc.fill_null(arr, pa.scalar([], type=arr.type))
    offsets = arr.offsets.to_numpy()
    start = offsets[0]
    lengths = np.diff(offsets)
    values = arr.values.slice(start, offsets[-1] - start).to_numpy(zero_copy_only=False)
    b = lengths.shape[0]
    w = int(lengths.max(initial=0)) if width is None else width
    if b and (lengths == lengths[0]).all():  # common case: one shape for the whole batch
        n = int(lengths[0])
        if n == w:  # copy: Arrow's buffers are read-only and must not back writable tensors
            return values.reshape(b, w).copy(), np.ones((b, w), dtype=bool)
        out = np.full((b, w), fill, dtype=values.dtype)
        out[:, :n] = values.reshape(b, n)
        mask = np.zeros((b, w), dtype=bool)
        mask[:, :n] = True
        return out, mask
    out = np.full((b, w), fill, dtype=values.dtype)
    mask = np.zeros((b, w), dtype=bool)
    rows = np.repeat(np.arange(b), lengths)
    pos = np.arange(values.shape[0]) - np.repeat(offsets[:-1] - start, lengths)
    out[rows, pos] = values
    mask[rows, pos] = True
    return out, mask


def _stack_tensor(parts: list[np.ndarray]) -> torch.Tensor:
    """Stack (B, A, T) arrays on a new last axis into a new, writable tensor."""
    return torch.from_numpy(np.stack(parts, axis=-1))


def table_to_scenario(table: pa.Table, device: torch.device | str = "cpu") -> Scenario:
    """Rows with LOAD_COLUMNS -> Scenario tensors (see sim/scenario.py for shapes)."""
    b = table.num_rows
    steps = set(table.column("num_steps").to_pylist())
    if len(steps) > 1:
        raise InputError(f"scenarios with different step counts in one batch: {sorted(steps)}")
    t = steps.pop() if steps else 91
    a = int(pc.max(table.column("num_objects")).as_py() or 0)

    def traj(name: str, fill=0) -> np.ndarray:
        values, _ = decode_blob_column(table.column(name), BLOB_DTYPES[name], a * t, fill)
        return values.reshape(b, a, t)

    valid = traj("traj_valid", False)
    invalid = torch.from_numpy(~valid)  # (B, A, T)
    log = Trajectory(
        xyz=_stack_tensor([traj("traj_x"), traj("traj_y"), traj("traj_z")]).masked_fill_(invalid[..., None], 0),
        yaw=wrap_angle(torch.from_numpy(traj("traj_bbox_yaw"))).masked_fill_(invalid, 0),
        vel=_stack_tensor([traj("traj_velocity_x"), traj("traj_velocity_y")]).masked_fill_(invalid[..., None], 0),
        dims=torch.from_numpy(padded_list(table.column("object_dims"), 3 * a)[0].reshape(b, a, 3)),
        valid=torch.from_numpy(valid),
    )
    obj = {name: padded_list(table.column(name), a, -1 if name in ("object_id", "object_type") else 0) for name in _OBJ}
    slot = obj["object_id"][1]
    objects = ObjectMeta(
        object_id=torch.from_numpy(obj["object_id"][0].astype(np.int64)),
        object_type=torch.from_numpy(obj["object_type"][0].astype(np.int64)),
        is_sdc=torch.from_numpy(obj["is_sdc"][0] == 1),
        tracks_to_predict=torch.from_numpy(obj["tracks_to_predict"][0] == 1),
        objects_of_interest=torch.from_numpy(obj["objects_of_interest"][0] == 1),
        slot_valid=torch.from_numpy(slot & valid.any(axis=-1)),
        sdc_index=torch.from_numpy(table.column("sdc_index").to_numpy().astype(np.int64)),
    )
    r = int(pc.max(table.column("num_roadgraph_points")).as_py() or 0)

    def blob(name: str, per_point: int = 1, fill=0) -> np.ndarray:
        return decode_blob_column(table.column(name), BLOB_DTYPES[name], per_point * r, fill)[0]

    roadgraph = RoadGraph(
        xyz=torch.from_numpy(blob("rg_xyz", 3).reshape(b, r, 3)),
        dir=torch.from_numpy(blob("rg_dir", 3).reshape(b, r, 3)),
        type=torch.from_numpy(blob("rg_type")),
        id=torch.from_numpy(blob("rg_id", fill=-1)),
        valid=torch.from_numpy(blob("rg_valid", fill=False)),
    )
    lights = int(pc.max(table.column("num_traffic_lights")).as_py() or 0)

    # Rows are (T, L_b) flattened and L_b may differ: re-pad so that slot l of step k lands at
    # [k, l] (one vectorised copy per distinct L_b, not per scenario).
    tl_rows = table.column("num_traffic_lights").to_numpy()

    def tl_grid(name: str, fill=0) -> np.ndarray:
        flat, _ = padded_list(table.column(name), t * lights, fill)
        out = np.full((b, t, lights), fill, dtype=flat.dtype)
        for lb in np.unique(tl_rows):
            rows = np.flatnonzero(tl_rows == lb)
            if lb:
                out[rows, :, :lb] = flat[rows, : t * lb].reshape(len(rows), t, lb)
        return out

    traffic_lights = TrafficLights(
        state=torch.from_numpy(tl_grid("tl_state").astype(np.int64)),
        xyz=torch.from_numpy(np.stack([tl_grid("tl_x"), tl_grid("tl_y"), tl_grid("tl_z")], axis=-1).astype(np.float32)),
        id=torch.from_numpy(tl_grid("tl_id", -1).astype(np.int64)),
        valid=torch.from_numpy(tl_grid("tl_valid", False).astype(bool)),
    )

    def segments(prefix: str) -> RectSegments:
        index, mask = padded_list(table.column(f"{prefix}_index"))
        parts = [padded_list(table.column(f"{prefix}_{name}"), index.shape[1]) for name in _SEG]
        return RectSegments(
            rect=torch.from_numpy(np.stack([p[0] for p in parts], axis=-1).astype(np.float32)),
            index=torch.from_numpy(index.astype(np.int64)),
            valid=torch.from_numpy(mask),
        )

    scenario = Scenario(
        scenario_id=tuple(table.column("scenario_id").to_pylist()),
        log=log,
        objects=objects,
        roadgraph=roadgraph,
        traffic_lights=traffic_lights,
        route=segments("route_seg"),
        road_edges=segments("edge_seg"),
    )
    return scenario.to(device) if torch.device(device).type != "cpu" else scenario


@dataclass(frozen=True)
class _RowRef:
    shard: int
    row: int


STORE_FORMAT = "ecd-scenario-store"
_SPLIT_KEYS = ("shards", "num_scenarios", "num_bytes", "input_bytes", "num_rejected", "inputs", "num_jobs", "config")


def read_store_manifest(root: Path) -> dict:
    """The store's manifest, checked: format, schema version, and the fields every reader uses."""
    root = Path(root)
    manifest = read_manifest(root)
    if manifest is None:
        raise InputError(f"{root}: not a scenario store (no manifest.json; was ingest interrupted?)")
    where = root / "manifest.json"
    if not isinstance(manifest, dict) or manifest.get("format") != STORE_FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise InputError(f"{where}: not an ecd scenario store manifest (format {found!r})")
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise InputError(f"{where}: store schema version {manifest.get('schema_version')!r}, this ecd reads "
                         f"version {SCHEMA_VERSION}; re-ingest the data with this version")  # fmt: skip
    splits = manifest.get("splits")
    if not isinstance(splits, dict):
        raise InputError(f"{where}: field 'splits' missing or not an object")
    for name, entry in splits.items():
        missing = [k for k in _SPLIT_KEYS if not isinstance(entry, dict) or k not in entry]
        if missing:
            raise InputError(f"{where}: split '{name}': field {missing[0]!r} missing")
    return manifest


def read_shard(path: Path, split: str, columns: Sequence[str]) -> pa.Table:
    """One store shard's columns; a missing, truncated, foreign or damaged file (page checksums,
    written by `ecd ingest`) is a one-line error."""
    try:
        return pq.read_table(path, columns=list(columns), page_checksum_verification=True)
    except (OSError, pa.ArrowException) as exc:
        reason = "missing" if not Path(path).exists() else f"unreadable: {str(exc).splitlines()[0]}"
        raise InputError(
            f"{path}: split '{split}': store shard {reason}; the store is damaged: ingest the split again into "
            f"a new store (`ecd ingest SOURCES --out NEW_STORE --split {split}`)"
        ) from None


class ScenarioStore:
    """Read access to a store written by `ecd ingest` (only shards listed in its manifest)."""

    def __init__(self, root: str | Path, cache_shards: int = 4) -> None:
        self.root = Path(root)
        manifest = read_store_manifest(self.root)
        expected = {f.name: str(f.type) for f in SCHEMA}
        stored = manifest.get("schema", {})
        if stored != expected:
            column = next((n for n in expected if stored.get(n) != expected[n]), next(iter(stored), "?"))
            raise InputError(
                f"{self.root}: store schema differs from this ecd's (column {column!r}: {stored.get(column)} vs "
                f"{expected.get(column)}); re-ingest it with this version"
            )
        self.manifest = manifest
        self._index: dict[str, tuple[list[Path], dict[str, _RowRef]]] = {}
        self._cache: OrderedDict[Path, pa.Table] = OrderedDict()
        self._cache_shards = cache_shards
        self._lock = threading.Lock()

    @property
    def splits(self) -> list[str]:
        return sorted(self.manifest.get("splits", {}))

    def _split(self, split: str) -> tuple[list[Path], dict[str, _RowRef]]:
        if split not in self.manifest.get("splits", {}):
            raise InputError(f"{self.root}: store has no split '{split}' (has: {', '.join(self.splits) or 'none'})")
        if split not in self._index:
            shards = [self.root / s["path"] for s in self.manifest["splits"][split]["shards"]]
            index: dict[str, _RowRef] = {}
            for i, path in enumerate(shards):
                ids = read_shard(path, split, ["scenario_id"]).column(0).to_pylist()
                index.update({sid: _RowRef(i, r) for r, sid in enumerate(ids)})
            self._index[split] = (shards, index)
        return self._index[split]

    def ids(self, split: str) -> list[str]:
        """Scenario ids of a split in store order."""
        return list(self._split(split)[1])

    def _shard_table(self, path: Path, split: str) -> pa.Table:
        with self._lock:
            if path in self._cache:
                self._cache.move_to_end(path)
                return self._cache[path]
        table = read_shard(path, split, LOAD_COLUMNS)  # outside the lock: reads overlap
        with self._lock:
            self._cache[path] = table
            if len(self._cache) > self._cache_shards:
                self._cache.popitem(last=False)
        return table

    def table(self, split: str, ids: Sequence[str]) -> pa.Table:
        """The store rows of `ids` (in that order) with LOAD_COLUMNS."""
        shards, index = self._split(split)
        try:
            refs = [index[i] for i in ids]
        except KeyError as exc:
            raise InputError(f"{self.root}: split '{split}' has no scenario {exc.args[0]!r}") from None
        by_shard: dict[int, list[int]] = {}
        for pos, ref in enumerate(refs):
            by_shard.setdefault(ref.shard, []).append(pos)
        parts, order = [], []
        for shard, positions in by_shard.items():
            rows = np.array([refs[p].row for p in positions], dtype=np.int64)
            table = self._shard_table(shards[shard], split)
            if (np.diff(rows) == 1).all():  # a run of consecutive rows (store order): zero-copy slice
                parts.append(table.slice(int(rows[0]), len(rows)))
            else:
                parts.append(table.take(pa.array(rows)))
            order.extend(positions)
        table = pa.concat_tables(parts) if parts else self._shard_table(shards[0], split).slice(0, 0)
        if order != sorted(order):
            table = table.take(pa.array(np.argsort(order), type=pa.int64()))
        return table

    def load(self, split: str, ids: Sequence[str], device: torch.device | str = "cpu") -> Scenario:
        """Scenarios `ids` of `split` as one padded batch on `device`."""
        return table_to_scenario(self.table(split, ids), device)

    def batches(
        self,
        split: str,
        batch_size: int,
        device: torch.device | str = "cpu",
        ids: Sequence[str] | None = None,
        shuffle: bool = False,
        seed: int = 0,
        prefetch: int = 2,
    ) -> Iterator[Scenario]:
        """Batches of `batch_size` scenarios (the last may be smaller), store order or shuffled.

        `prefetch` threads prepare the next batches while the caller works on this one (Parquet
        decoding and numpy copies release the GIL); 0 loads each batch on demand.
        """
        chosen = list(ids) if ids is not None else self.ids(split)
        if shuffle:
            perm = np.random.default_rng(seed).permutation(len(chosen))
            chosen = [chosen[i] for i in perm]
        chunks = [chosen[k * batch_size : (k + 1) * batch_size] for k in range(math.ceil(len(chosen) / batch_size))]
        if prefetch <= 0:
            for chunk in chunks:
                yield self.load(split, chunk, device)
            return
        with ThreadPoolExecutor(max_workers=prefetch, thread_name_prefix="ecd-loader") as pool:
            pending: deque[Future[Scenario]] = deque()
            for chunk in chunks:
                pending.append(pool.submit(self.load, split, chunk, "cpu"))
                if len(pending) > prefetch:
                    yield pending.popleft().result().to(device)
            while pending:
                yield pending.popleft().result().to(device)


def store_hash(store: Path) -> str:
    """sha256 of the store's manifest: what every derived output records as its input."""
    path = Path(store) / "manifest.json"
    if not path.is_file():
        raise InputError(f"{store}: not a scenario store (no manifest.json); run `ecd ingest` first")
    return hashlib.sha256(path.read_bytes()).hexdigest()
