"""Ingesting the real WOMD sample: known facts, and stored values equal the decoded record bit for bit."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.store.blob import decode_blob
from pipeline.store.ingest_jobs import IngestConfig, run
from pipeline.store.loader import ScenarioStore
from pipeline.store.schema import BLOB_DTYPES
from pipeline.womd.example_proto import decode_example
from pipeline.womd.features import PERIODS, TL_FLOAT_FIELDS, TL_INT_FIELDS, TRACK_FLOAT_FIELDS
from pipeline.womd.tfrecord import iter_records


@pytest.fixture(scope="module")
def sample_store(womd_sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("store")
    result = run(IngestConfig(sources=(str(womd_sample),), out=out))
    assert result.finalized
    return out


def _bits(a: np.ndarray) -> np.ndarray:
    """Exact comparison of floats (NaN payloads and -0.0 included)."""
    a = np.asarray(a)
    return a.view(np.uint32) if a.dtype == np.float32 else a


def test_sample_facts(sample_store):
    store = ScenarioStore(sample_store)
    assert store.ids("train") == ["a3bb37c25ce56418"]
    s = store.load("train", ["a3bb37c25ce56418"])
    assert int(s.objects.sdc_index[0]) == 8
    assert bool(s.objects.is_sdc[0, 8]) and int(s.objects.is_sdc.sum()) == 1
    assert int(s.log.valid[0, :, 10].sum()) == 73
    assert s.roadgraph.xyz.shape == (1, 20000, 3)
    types = s.objects.object_type[0].tolist()
    assert (types.count(1), types.count(2), types.count(3)) == (119, 8, 1)
    rg_types = sorted(set(s.roadgraph.type[0][s.roadgraph.valid[0]].tolist()))
    assert rg_types == [2, 3, 6, 7, 11, 12, 15, 16]
    manifest = store.manifest["splits"]["train"]
    assert manifest["num_scenarios"] == 1 and manifest["num_rejected"] == 0
    assert manifest["num_bytes"] <= 0.5 * manifest["input_bytes"]  # store-size target


def test_stored_values_equal_record(sample_store, womd_sample):
    ((_, data),) = list(iter_records(womd_sample))
    feats = {k: np.asarray(v.value) for k, v in decode_example(data).items() if v.kind != "bytes"}
    shard = sample_store / ScenarioStore(sample_store).manifest["splits"]["train"]["shards"][0]["path"]
    row = pq.read_table(shard).to_pylist()[0]
    col = {k: np.asarray(v) if isinstance(v, list) else v for k, v in row.items()}
    a, t = col["num_objects"], col["num_steps"]
    lo = 0
    for period, steps in PERIODS.items():
        for name in (*TRACK_FLOAT_FIELDS, "valid", "timestamp_micros"):
            stored = decode_blob(col[f"traj_{name}"], BLOB_DTYPES[f"traj_{name}"])
            stored = stored.reshape(a, t)[:, lo : lo + steps].ravel()
            src = feats[f"state/{period}/{name}"]
            if name == "valid":
                stored = stored.astype(np.int64)
            else:
                stored = stored.astype(src.dtype)
            np.testing.assert_array_equal(_bits(stored), _bits(src), err_msg=f"state/{period}/{name}")
        lights = col["num_traffic_lights"]
        for name in (*TL_INT_FIELDS, *TL_FLOAT_FIELDS):
            stored = col[f"tl_{name}"].reshape(t, lights)[lo : lo + steps].ravel()
            src = feats[f"traffic_light_state/{period}/{name}"]
            np.testing.assert_array_equal(_bits(stored.astype(src.dtype)), _bits(src), err_msg=f"tl {period}/{name}")
        lo += steps
    for name in ("id", "type"):
        np.testing.assert_array_equal(_bits(col[f"object_{name}"].astype(np.float32)), _bits(feats[f"state/{name}"]))
    for name in ("is_sdc", "tracks_to_predict", "objects_of_interest", "difficulty_level"):
        np.testing.assert_array_equal(col[name], feats[f"state/{name}"])
    for name in ("xyz", "dir", "id", "type", "valid"):
        stored = decode_blob(col[f"rg_{name}"], BLOB_DTYPES[f"rg_{name}"])
        src = feats[f"roadgraph_samples/{name}"]
        np.testing.assert_array_equal(_bits(stored.astype(src.dtype)), _bits(src), err_msg=name)
    ts = np.concatenate([feats[f"traffic_light_state/{p}/timestamp_micros"] for p in PERIODS])
    np.testing.assert_array_equal(col["tl_timestamp_micros"], ts)
    assert col["scenario_id"] == "a3bb37c25ce56418" and col["sdc_index"] == 8


def test_loader_tensors_follow_waymax_conventions(sample_store, womd_sample):
    ((_, data),) = list(iter_records(womd_sample))
    feats = {k: np.asarray(v.value) for k, v in decode_example(data).items() if v.kind != "bytes"}
    s = ScenarioStore(sample_store).load("train", ["a3bb37c25ce56418"])

    def full(name):
        return np.concatenate([feats[f"state/{p}/{name}"].reshape(128, -1) for p in PERIODS], axis=1)

    valid = full("valid").astype(bool)
    # dims: mean over valid steps, per object (a plain loop as reference)
    for i in range(128):
        if valid[i].any():
            for k, name in enumerate(("length", "width", "height")):
                assert s.log.dims[0, i, k].item() == pytest.approx(float(full(name)[i][valid[i]].mean()), rel=1e-6)
    yaw = s.log.yaw[0].numpy()
    assert (yaw[valid] >= -np.pi).all() and (yaw[valid] < np.pi).all()
    raw = full("bbox_yaw")[valid]
    np.testing.assert_allclose(np.cos(yaw[valid]), np.cos(raw), atol=1e-5)
    np.testing.assert_allclose(np.sin(yaw[valid]), np.sin(raw), atol=1e-5)
    assert (s.log.xyz[0][~torch_bool(valid)] == 0).all()  # padding holds zeros
    np.testing.assert_array_equal(s.log.xyz[0, :, :, 0].numpy()[valid], full("x")[valid])


def torch_bool(a: np.ndarray):
    import torch

    return torch.from_numpy(a)
