"""Loader tensors against a per-scenario loop over the decoded records (mixed shapes, padding)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from procedural import make_scenario

from pipeline.store.ingest_jobs import IngestConfig, run
from pipeline.store.loader import ScenarioStore
from pipeline.store.segments import SegmentConfig, road_edge_segments, route_segments
from pipeline.womd.features import WomdScenario, encode_scenario
from pipeline.womd.tfrecord import TFRecordWriter
from sim.errors import UserError
from sim.scenario import CURRENT_STEP


def _shrink(s: WomdScenario, objects: int, points: int) -> WomdScenario:
    """Fewer object slots, fewer roadgraph points and no traffic lights (shapes differ in a batch)."""
    return dataclasses.replace(
        s, scenario_id=s.scenario_id + "-small", object_id=s.object_id[:objects], object_type=s.object_type[:objects],
        is_sdc=s.is_sdc[:objects], tracks_to_predict=s.tracks_to_predict[:objects],
        objects_of_interest=s.objects_of_interest[:objects],
        tracks={k: v[:objects] for k, v in s.tracks.items()}, valid=s.valid[:objects],
        timestamp_micros=s.timestamp_micros[:objects], rg_xyz=s.rg_xyz[:points], rg_dir=s.rg_dir[:points],
        rg_id=s.rg_id[:points], rg_type=s.rg_type[:points], rg_valid=s.rg_valid[:points], tl=None,
        tl_timestamp_micros=None,
    )  # fmt: skip


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mixed")
    a = make_scenario(1, "a")
    b = make_scenario(2, "b")
    sdc_b = b.sdc_index
    small = _shrink(b, max(sdc_b + 1, 12), 2500)
    scenarios = [a, small, make_scenario(3, "c")]
    path = tmp / "mixed.tfrecord"
    with TFRecordWriter(path) as w:
        for s in scenarios:
            w.write(encode_scenario(s))
    run(IngestConfig(sources=(str(path),), out=tmp / "store", records_per_shard=2))
    return ScenarioStore(tmp / "store"), scenarios


def test_padded_batch_matches_loop_reference(mixed):
    store, scenarios = mixed
    ids = [s.scenario_id for s in scenarios][::-1]  # order across shards is the requested one
    batch = store.load("train", ids)
    ref = scenarios[::-1]
    assert batch.scenario_id == tuple(ids)
    a_max = max(s.num_objects for s in ref)
    r_max = max(len(s.rg_id) for s in ref)
    assert batch.log.xyz.shape == (3, a_max, 91, 3)
    assert batch.roadgraph.xyz.shape == (3, r_max, 3)
    for b, s in enumerate(ref):
        a = s.num_objects
        valid = torch.from_numpy(s.valid)
        assert torch.equal(batch.log.valid[b, :a], valid)
        assert not batch.log.valid[b, a:].any() and not batch.objects.slot_valid[b, a:].any()
        assert batch.log.xyz[b, a:].abs().sum() == 0 and (batch.objects.object_id[b, a:] == -1).all()
        for k, name in enumerate(("x", "y", "z")):
            expect = torch.from_numpy(np.where(s.valid, s.tracks[name], 0))
            assert torch.equal(batch.log.xyz[b, :a, :, k], expect)
        for i in range(a):  # dims: mean over valid steps (loop reference)
            if s.valid[i].any():
                expect = [float(s.tracks[n][i][s.valid[i]].mean()) for n in ("length", "width", "height")]
                np.testing.assert_allclose(batch.log.dims[b, i].numpy(), expect, rtol=1e-6)
        assert int(batch.objects.sdc_index[b]) == s.sdc_index
        assert batch.objects.is_sdc[b].nonzero().flatten().tolist() == [s.sdc_index]
        r = len(s.rg_id)
        assert torch.equal(batch.roadgraph.valid[b, :r], torch.from_numpy(s.rg_valid))
        assert not batch.roadgraph.valid[b, r:].any()
        assert torch.equal(batch.roadgraph.xyz[b, :r], torch.from_numpy(s.rg_xyz))
        assert torch.equal(batch.roadgraph.type[b, :r], torch.from_numpy(s.rg_type))
        if s.tl is None:
            assert not batch.traffic_lights.valid[b].any()
        else:
            lights = s.tl["state"].shape[1]
            assert torch.equal(batch.traffic_lights.state[b, :, :lights], torch.from_numpy(s.tl["state"]))
            assert torch.equal(batch.traffic_lights.valid[b, :, :lights], torch.from_numpy(s.tl["valid"] == 1))
        cfg = SegmentConfig()
        route, width = route_segments(s, cfg)
        n = len(route)
        assert batch.route.valid[b].sum() == n and batch.route.valid[b, :n].all()
        np.testing.assert_array_equal(batch.route.rect[b, :n, 0].numpy(), route.x)
        np.testing.assert_allclose(batch.route.rect[b, :n, 2].numpy(), width, rtol=1e-6)
        edges, _, _ = road_edge_segments(s, cfg)
        assert int(batch.road_edges.valid[b].sum()) == len(edges)
        np.testing.assert_array_equal(batch.road_edges.rect[b, : len(edges), 4].numpy(), edges.yaw)


def test_batches_cover_the_split_once_in_order_and_shuffled(mixed):
    store, _scenarios = mixed
    ids = store.ids("train")
    seen = [sid for batch in store.batches("train", 2) for sid in batch.scenario_id]
    assert seen == ids
    shuffled = [sid for batch in store.batches("train", 2, shuffle=True, seed=5) for sid in batch.scenario_id]
    assert sorted(shuffled) == sorted(ids)
    again = [sid for batch in store.batches("train", 2, shuffle=True, seed=5) for sid in batch.scenario_id]
    assert shuffled == again


def test_unknown_ids_and_splits_are_user_errors(mixed):

    store, _ = mixed
    with pytest.raises(UserError, match="has no scenario 'zzz'"):
        store.load("train", ["zzz"])
    with pytest.raises(UserError, match="no split 'val'"):
        store.ids("val")


def test_route_of_a_still_sdc_is_one_zero_length_segment():
    s = make_scenario(4, "still")
    sdc = s.sdc_index
    for name in ("x", "y"):
        s.tracks[name][sdc] = s.tracks[name][sdc, CURRENT_STEP]
    route, _ = route_segments(s, SegmentConfig())
    assert len(route) == 1 and route.length[0] == 0
    assert route.yaw[0] == np.float32(s.tracks["bbox_yaw"][sdc, CURRENT_STEP])


def test_a_store_with_another_schema_is_refused(mixed, tmp_path):
    import json
    import shutil

    store, _ = mixed
    copy = tmp_path / "old"
    shutil.copytree(store.root, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["schema"]["traj_x"] = "list<element: float>"  # as written by an earlier layout
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(UserError, match="column 'traj_x'"):
        ScenarioStore(copy)
