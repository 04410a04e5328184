"""Store -> padded, masked torch tensors (`sim.scenario.Scenario`), in batches, on a device.

Rows are read with pyarrow (only the columns the tensors need); list columns are turned into
padded arrays with one vectorised scatter per column, no Python loop over scenarios.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch

from pipeline.errors import InputError
from pipeline.ingest import read_manifest
from sim.scenario import ObjectMeta, RectSegments, RoadGraph, Scenario, TrafficLights, Trajectory

_TRAJ = ("traj_x", "traj_y", "traj_z", "traj_bbox_yaw", "traj_velocity_x", "traj_velocity_y",
         "traj_length", "traj_width", "traj_height", "traj_valid", "traj_timestamp_micros")  # fmt: skip
_OBJ = ("object_id", "object_type", "is_sdc", "tracks_to_predict", "objects_of_interest")
_RG = ("rg_xyz", "rg_dir", "rg_type", "rg_id", "rg_valid")
_TL = ("tl_state", "tl_x", "tl_y", "tl_z", "tl_id", "tl_valid")
_SEG = ("x", "y", "width", "length", "yaw")
LOAD_COLUMNS = (
    ("scenario_id", "num_objects", "num_steps", "num_traffic_lights", "sdc_index")
    + _TRAJ + _OBJ + _RG + _TL
    + tuple(f"route_seg_{n}" for n in _SEG) + ("route_seg_index",)
    + tuple(f"edge_seg_{n}" for n in _SEG) + ("edge_seg_index",)
)  # fmt: skip


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap radians to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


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
    if width is None and b and (lengths == w).all():
        return values.reshape(b, w), np.ones((b, w), dtype=bool)
    out = np.full((b, w), fill, dtype=values.dtype)
    mask = np.zeros((b, w), dtype=bool)
    rows = np.repeat(np.arange(b), lengths)
    pos = np.arange(values.shape[0]) - np.repeat(offsets[:-1] - start, lengths)
    out[rows, pos] = values
    mask[rows, pos] = True
    return out, mask


def table_to_scenario(table: pa.Table, device: torch.device | str = "cpu") -> Scenario:
    """Rows with LOAD_COLUMNS -> Scenario tensors (see sim/scenario.py for shapes)."""
    b = table.num_rows
    steps = set(table.column("num_steps").to_pylist())
    if len(steps) > 1:
        raise InputError(f"scenarios with different step counts in one batch: {sorted(steps)}")
    t = steps.pop() if steps else 91
    a = int(pc.max(table.column("num_objects")).as_py() or 0)

    def traj(name: str, fill=0) -> np.ndarray:
        values, _ = padded_list(table.column(name), a * t, fill)
        return values.reshape(b, a, t)

    valid = traj("traj_valid", False)
    xyz = np.stack([traj("traj_x"), traj("traj_y"), traj("traj_z")], axis=-1)
    yaw = wrap_angle(traj("traj_bbox_yaw"))
    vel = np.stack([traj("traj_velocity_x"), traj("traj_velocity_y")], axis=-1)
    dims_steps = np.stack([traj("traj_length"), traj("traj_width"), traj("traj_height")], axis=-1)  # (B, A, T, 3)
    count = valid.sum(axis=-1, keepdims=True)  # (B, A, 1)
    dims = (np.where(valid[..., None], dims_steps, 0).sum(axis=2, dtype=np.float64) / np.maximum(count, 1)).astype(
        np.float32
    )
    where_valid = lambda x: np.where(valid[..., None] if x.ndim == 4 else valid, x, 0)  # noqa: E731
    log = Trajectory(
        xyz=torch.from_numpy(where_valid(xyz).astype(np.float32)),
        yaw=torch.from_numpy(where_valid(yaw).astype(np.float32)),
        vel=torch.from_numpy(where_valid(vel).astype(np.float32)),
        dims=torch.from_numpy(dims),
        valid=torch.from_numpy(valid),
        timestamp_micros=torch.from_numpy(where_valid(traj("traj_timestamp_micros")).astype(np.int64)),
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
    rg_valid, rg_mask = padded_list(table.column("rg_valid"), None, False)
    r = rg_valid.shape[1]
    rg_xyz, _ = padded_list(table.column("rg_xyz"), 3 * r)
    rg_dir, _ = padded_list(table.column("rg_dir"), 3 * r)
    roadgraph = RoadGraph(
        xyz=torch.from_numpy(rg_xyz.reshape(b, r, 3)),
        dir=torch.from_numpy(rg_dir.reshape(b, r, 3)),
        type=torch.from_numpy(padded_list(table.column("rg_type"), r)[0].astype(np.int64)),
        id=torch.from_numpy(padded_list(table.column("rg_id"), r, -1)[0].astype(np.int64)),
        valid=torch.from_numpy(rg_valid & rg_mask),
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


class ScenarioStore:
    """Read access to a store written by `ecd ingest` (only shards listed in its manifest)."""

    def __init__(self, root: str | Path, cache_shards: int = 4) -> None:
        self.root = Path(root)
        manifest = read_manifest(self.root)
        if manifest is None:
            raise InputError(f"{self.root}: not a scenario store (no manifest.json; was ingest interrupted?)")
        self.manifest = manifest
        self._index: dict[str, tuple[list[Path], dict[str, _RowRef]]] = {}
        self._cache: OrderedDict[Path, pa.Table] = OrderedDict()
        self._cache_shards = cache_shards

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
                ids = pq.read_table(path, columns=["scenario_id"]).column(0).to_pylist()
                index.update({sid: _RowRef(i, r) for r, sid in enumerate(ids)})
            self._index[split] = (shards, index)
        return self._index[split]

    def ids(self, split: str) -> list[str]:
        """Scenario ids of a split in store order."""
        return list(self._split(split)[1])

    def _shard_table(self, path: Path) -> pa.Table:
        if path in self._cache:
            self._cache.move_to_end(path)
            return self._cache[path]
        table = pq.read_table(path, columns=list(LOAD_COLUMNS))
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
            rows = pa.array([refs[p].row for p in positions], type=pa.int64())
            parts.append(self._shard_table(shards[shard]).take(rows))
            order.extend(positions)
        table = pa.concat_tables(parts) if parts else self._shard_table(shards[0]).slice(0, 0)
        return table.take(pa.array(np.argsort(order), type=pa.int64()))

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
    ) -> Iterator[Scenario]:
        """Batches of `batch_size` scenarios (the last may be smaller), store order or shuffled."""
        chosen = list(ids) if ids is not None else self.ids(split)
        if shuffle:
            perm = np.random.default_rng(seed).permutation(len(chosen))
            chosen = [chosen[i] for i in perm]
        for k in range(math.ceil(len(chosen) / batch_size)):
            yield self.load(split, chosen[k * batch_size : (k + 1) * batch_size], device)
