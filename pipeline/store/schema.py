"""The Parquet scenario store's row schema: one row per scenario (docs/store.md).

The large per-step and per-point arrays (`traj_*`: (A, T); `rg_*`: (R,) or (R, 3)) are
byte-plane blobs (pipeline/blob.py), row-major: decoding a list column costs a Parquet level per
element, a blob one reshape, and blobs compress better. Per-object metadata, traffic lights and
segments are list columns; summaries are scalars. The row's `num_objects`, `num_steps`,
`num_roadgraph_points` and `num_traffic_lights` give the shapes back. Float columns are float32
with the record's exact bits; 0/1 int64 features (valid flags) are stored as bool.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from pipeline.store.blob import blob_array
from pipeline.store.segments import SegmentConfig, road_edge_segments, route_segments
from pipeline.womd.features import PATH_FIELDS, TL_FLOAT_FIELDS, TL_INT_FIELDS, TRACK_FLOAT_FIELDS, WomdScenario
from sim.scenario import CURRENT_STEP, NUM_STEPS, ObjectType

SCHEMA_VERSION = 1

_F32, _I64, _BOOL = pa.float32(), pa.int64(), pa.bool_()
SEGMENT_FLOAT_FIELDS = ("x", "y", "width", "length", "yaw")
# Blob columns and the dtype of their values. traj_*: (A, T); rg_xyz, rg_dir: (R, 3); rg_*: (R,).
BLOB_DTYPES = {
    **{f"traj_{n}": np.float32 for n in TRACK_FLOAT_FIELDS},
    "traj_valid": np.bool_,
    "traj_timestamp_micros": np.int64,
    "rg_xyz": np.float32, "rg_dir": np.float32, "rg_id": np.int64, "rg_type": np.int64, "rg_valid": np.bool_,
}  # fmt: skip


def _list(t: pa.DataType) -> pa.DataType:
    return pa.list_(t)


def _fields() -> list[pa.Field]:
    f = [
        pa.field("scenario_id", pa.string(), nullable=False),
        pa.field("source_file", pa.string(), nullable=False),
        pa.field("source_record", _I64, nullable=False),
        pa.field("num_objects", pa.int32(), nullable=False),
        pa.field("num_steps", pa.int32(), nullable=False),
        pa.field("num_roadgraph_points", pa.int32(), nullable=False),
        pa.field("num_traffic_lights", pa.int32(), nullable=False),
        pa.field("sdc_index", pa.int32(), nullable=False),
        # Summary columns for queries (derived, cheap).
        pa.field("num_valid_current", pa.int32(), nullable=False),
        pa.field("num_vehicles", pa.int32(), nullable=False),
        pa.field("num_pedestrians", pa.int32(), nullable=False),
        pa.field("num_cyclists", pa.int32(), nullable=False),
        pa.field("sdc_speed_current", _F32, nullable=False),
        pa.field("sdc_route_length", _F32, nullable=False),
        # Objects (A,).
        pa.field("object_id", _list(_F32)),
        pa.field("object_type", _list(_F32)),
        pa.field("is_sdc", _list(_I64)),
        pa.field("tracks_to_predict", _list(_I64)),
        pa.field("objects_of_interest", _list(_I64)),
        pa.field("difficulty_level", _list(_I64), nullable=True),
        # (A, 3) length, width, height: mean over valid steps (Waymax's constant object size).
        pa.field("object_dims", _list(_F32)),
    ]
    # Tracks (A, T).
    f += [pa.field(name, pa.binary()) for name in BLOB_DTYPES if name.startswith("traj_")]
    # Roadgraph (R, 3) and (R,): byte-plane blobs (pipeline/blob.py), dtypes in BLOB_DTYPES.
    f += [pa.field(name, pa.binary()) for name in BLOB_DTYPES if name.startswith("rg_")]
    # Traffic lights (T, L); null when the record has none.
    f += [pa.field(f"tl_{n}", _list(_BOOL if n == "valid" else _I64), nullable=True) for n in TL_INT_FIELDS]
    f += [pa.field(f"tl_{n}", _list(_F32), nullable=True) for n in TL_FLOAT_FIELDS]
    f += [pa.field("tl_timestamp_micros", _list(_I64), nullable=True)]
    # Optional path samples (WOMD v1.3.1), flat as in the record.
    f += [pa.field(f"path_{n}", _list(_F32 if k == "float" else _I64), nullable=True) for n, k in PATH_FIELDS.items()]
    # Static rectangles in world frame (SPEC §3), from RDP at ingest.
    f += [pa.field(f"route_seg_{n}", _list(_F32)) for n in SEGMENT_FLOAT_FIELDS]
    f += [pa.field("route_seg_index", _list(pa.int32()))]
    f += [pa.field(f"edge_seg_{n}", _list(_F32)) for n in SEGMENT_FLOAT_FIELDS]
    f += [
        pa.field("edge_seg_index", _list(pa.int32())),
        pa.field("edge_seg_polyline_id", _list(_I64)),
        pa.field("edge_seg_type", _list(_I64)),
    ]
    return f


SCHEMA = pa.schema(_fields())


def object_dims(s: WomdScenario) -> np.ndarray:
    """(A, 3) float32 (length, width, height) averaged over each object's valid steps; 0 if never valid."""
    dims = np.stack([s.tracks[n] for n in ("length", "width", "height")], axis=-1)  # (A, T, 3)
    count = s.valid.sum(axis=1)[:, None]  # (A, 1)
    total = np.where(s.valid[..., None], dims, 0).sum(axis=1, dtype=np.float64)  # (A, 3)
    return (total / np.maximum(count, 1)).astype(np.float32)


def scenario_row(s: WomdScenario, source_file: str, source_record: int, cfg: SegmentConfig) -> dict:
    """One scenario -> {column: scalar or 1-D numpy array} in SCHEMA order."""
    sdc = s.sdc_index
    valid_now = s.valid[:, CURRENT_STEP]
    types_now = s.object_type[valid_now]
    route, route_width = route_segments(s, cfg)
    edges, edge_ids, edge_types = road_edge_segments(s, cfg)
    row: dict = {
        "scenario_id": s.scenario_id,
        "source_file": source_file,
        "source_record": source_record,
        "num_objects": s.num_objects,
        "num_steps": NUM_STEPS,
        "num_roadgraph_points": int(s.rg_id.shape[0]),
        "num_traffic_lights": 0 if s.tl is None else int(s.tl["state"].shape[1]),
        "sdc_index": sdc,
        "num_valid_current": int(valid_now.sum()),
        "num_vehicles": int((types_now == ObjectType.VEHICLE).sum()),
        "num_pedestrians": int((types_now == 2).sum()),
        "num_cyclists": int((types_now == 3).sum()),
        "sdc_speed_current": float(
            np.hypot(s.tracks["velocity_x"][sdc, CURRENT_STEP], s.tracks["velocity_y"][sdc, CURRENT_STEP])
        ),
        "sdc_route_length": float(route.length.sum()),
        "object_id": s.object_id,
        "object_type": s.object_type,
        "is_sdc": s.is_sdc,
        "tracks_to_predict": s.tracks_to_predict,
        "objects_of_interest": s.objects_of_interest,
        "difficulty_level": s.difficulty_level,
        "object_dims": object_dims(s).ravel(),
    }
    for n in TRACK_FLOAT_FIELDS:
        row[f"traj_{n}"] = s.tracks[n].ravel()
    row["traj_valid"] = s.valid.ravel()
    row["traj_timestamp_micros"] = s.timestamp_micros.ravel()
    row.update(rg_xyz=s.rg_xyz.ravel(), rg_dir=s.rg_dir.ravel(), rg_id=s.rg_id, rg_type=s.rg_type, rg_valid=s.rg_valid)
    for n in TL_INT_FIELDS + TL_FLOAT_FIELDS:
        value = None if s.tl is None else s.tl[n].ravel()
        row[f"tl_{n}"] = value.astype(bool) if (n == "valid" and value is not None) else value
    row["tl_timestamp_micros"] = s.tl_timestamp_micros
    for n in PATH_FIELDS:
        row[f"path_{n}"] = s.paths.get(n)
    n_route, n_edge = len(route), len(edges)
    row.update(
        route_seg_x=route.x, route_seg_y=route.y, route_seg_width=np.full(n_route, route_width, np.float32),
        route_seg_length=route.length, route_seg_yaw=route.yaw, route_seg_index=np.arange(n_route, dtype=np.int32),
        edge_seg_x=edges.x, edge_seg_y=edges.y, edge_seg_width=np.full(n_edge, cfg.edge_width, np.float32),
        edge_seg_length=edges.length, edge_seg_yaw=edges.yaw, edge_seg_index=np.arange(n_edge, dtype=np.int32),
        edge_seg_polyline_id=edge_ids, edge_seg_type=edge_types,
    )  # fmt: skip
    return row


def _list_column(values: list, field: pa.Field) -> pa.Array:
    """Rows of 1-D numpy arrays (or None) -> a ListArray built from one concatenated buffer."""
    value_type = field.type.value_type
    lengths = np.array([0 if v is None else len(v) for v in values], dtype=np.int32)
    offsets = np.zeros(len(values) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    parts = [v for v in values if v is not None]
    np_dtype = value_type.to_pandas_dtype()
    flat = np.concatenate(parts).astype(np_dtype, copy=False) if parts else np.zeros(0, np_dtype)
    mask = np.array([v is None for v in values])
    offsets_arr = pa.array(offsets, type=pa.int32())
    arr = pa.ListArray.from_arrays(
        offsets_arr, pa.array(flat, type=value_type), mask=pa.array(mask) if mask.any() else None
    )
    return arr.cast(field.type) if arr.type != field.type else arr


def rows_to_table(rows: list[dict]) -> pa.Table:
    """Rows from `scenario_row` -> a pa.Table with SCHEMA (empty table for no rows)."""
    columns = []
    for field in SCHEMA:
        values = [r[field.name] for r in rows]
        if field.name in BLOB_DTYPES:
            columns.append(blob_array(values))
        elif pa.types.is_list(field.type):
            columns.append(_list_column(values, field))
        else:
            columns.append(pa.array(values, type=field.type))
    return pa.Table.from_arrays(columns, schema=SCHEMA)
