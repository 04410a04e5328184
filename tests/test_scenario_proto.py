"""WOMD Scenario protos: the real sample against a field-by-field reference parse, hand-built
fixtures for every conversion rule, capacities, bad records, and the tf.Example round trip."""

from __future__ import annotations

import math
import struct

import numpy as np
import pyarrow.parquet as pq
import pytest
import scenariokit as sk
from typer.testing import CliRunner

from cli import app
from pipeline.store.ingest_jobs import IngestConfig, run
from pipeline.store.loader import ScenarioStore
from pipeline.util.input_error import InputError
from pipeline.womd.capacity import fit_roadgraph
from pipeline.womd.example_proto import Feature
from pipeline.womd.features import encode_scenario, parse_features, scenario_to_features
from pipeline.womd.scenario_proto import decode_scenario_proto, is_scenario_proto
from pipeline.womd.tfrecord import TFRecordWriter, iter_records

# --------------------------------------------------------------------- an independent reference parse


def _ref_varint(buf: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if b < 0x80:
            return value, pos


def _ref_fields(buf: bytes) -> list[tuple[int, int, object]]:
    """(field, wire, value) of a message: ints for varints, bytes for everything else."""
    out, pos = [], 0
    while pos < len(buf):
        tag, pos = _ref_varint(buf, pos)
        field, wire = tag >> 3, tag & 7
        if wire == 0:
            value, pos = _ref_varint(buf, pos)
        else:
            size = {1: 8, 5: 4}.get(wire)
            if size is None:
                size, pos = _ref_varint(buf, pos)
            value, pos = buf[pos : pos + size], pos + size
        out.append((field, wire, value))
    return out


def _ref_point(buf: bytes) -> tuple[float, float, float]:
    xyz = [0.0, 0.0, 0.0]
    for f, _, v in _ref_fields(buf):
        xyz[f - 1] = struct.unpack("<d", v)[0]
    return tuple(xyz)


def _ref_tracks(buf: bytes) -> list[dict]:
    tracks = []
    for f, _, v in _ref_fields(buf):
        if f != 2:
            continue
        t = {"id": 0, "type": 0, "states": []}
        for g, _, w in _ref_fields(v):
            if g == 1:
                t["id"] = w
            elif g == 2:
                t["type"] = w
            elif g == 3:
                s = dict.fromkeys(range(2, 11), 0.0) | {11: 0}
                for h, _, x in _ref_fields(w):
                    s[h] = x if h == 11 else struct.unpack("<d" if h <= 4 else "<f", x)[0]
                t["states"].append(s)
        tracks.append(t)
    return tracks


@pytest.fixture(scope="module")
def sample_bytes(womd_scenario_sample) -> bytes:
    ((_, data),) = list(iter_records(womd_scenario_sample))
    return data


@pytest.fixture(scope="module")
def sample(sample_bytes):
    return decode_scenario_proto(sample_bytes, "fallback")


def test_the_sample_is_told_apart_from_a_tf_example(sample_bytes, womd_sample):
    ((_, example),) = list(iter_records(womd_sample))
    assert is_scenario_proto(sample_bytes) and not is_scenario_proto(example)


def test_the_sample_facts(sample):
    assert sample.scenario_id == "637f20cafde22ff8"
    assert sample.num_objects == 128
    assert np.flatnonzero(sample.tracks_to_predict).tolist() == [0, 1, 2]  # predicted tracks first
    assert sample.sdc_index == 3  # then the SDC (track 82 of 83)
    assert int(sample.valid[:, 10].sum()) == 50
    assert int((sample.object_id >= 0).sum()) == 83  # 83 tracks, 45 empty slots
    assert float(np.abs(sample.tracks["speed"][3][sample.valid[3]]).max()) < 0.01  # the SDC stands still
    assert sorted(set(sample.rg_type.tolist())) == [2, 3, 6, 7, 11, 15, 16, 17, 18, 19]
    assert sample.rg_id.shape == (20574,) and sample.rg_valid.all()
    assert (sample.tl["valid"].sum(axis=1) == 12).all()  # 12 signals at every step


def test_the_converted_sample_passes_every_tf_example_check(sample):
    features = {
        k: Feature("bytes", v) if isinstance(v, list) else Feature("float" if v.dtype.kind == "f" else "int64", v)
        for k, v in scenario_to_features(sample).items()
    }
    again = parse_features(features, "x")
    assert again.scenario_id == sample.scenario_id and np.array_equal(again.valid, sample.valid)
    assert np.array_equal(again.tracks["x"], sample.tracks["x"]) and np.array_equal(again.rg_dir, sample.rg_dir)


def test_the_sample_equals_a_field_by_field_reference_parse(sample, sample_bytes):
    tracks = _ref_tracks(sample_bytes)
    top = _ref_fields(sample_bytes)
    sdc = next(v for f, _, v in top if f == 6)
    predict = [dict((g, w) for g, _, w in _ref_fields(v)) for f, _, v in top if f == 11]
    # Slot order by hand: predicted tracks, the SDC, the rest by distance at t = 10 (invalid last).
    first = [p[1] for p in predict] + [sdc]
    rest = [i for i in range(len(tracks)) if i not in first]
    sx, sy = tracks[sdc]["states"][10][2], tracks[sdc]["states"][10][3]

    def key(i):
        s = tracks[i]["states"][10]
        return math.hypot(s[2] - sx, s[3] - sy) if s[11] else math.inf

    order = first + sorted(rest, key=key)
    assert sample.object_id[: len(order)].tolist() == [float(tracks[i]["id"]) for i in order]
    assert sample.object_type[: len(order)].tolist() == [float(tracks[i]["type"]) for i in order]
    assert sample.difficulty_level[:3].tolist() == [p.get(2, 0) for p in predict]
    names = {2: "x", 3: "y", 4: "z", 5: "length", 6: "width", 7: "height", 8: "bbox_yaw", 9: "velocity_x",
             10: "velocity_y"}  # fmt: skip
    for slot, i in enumerate(order):
        states = tracks[i]["states"]
        valid = np.array([s[11] for s in states], bool)
        assert (sample.valid[slot] == valid).all()
        for field, name in names.items():
            want = np.where(valid, np.array([s[field] for s in states], np.float32), np.float32(-1))
            assert (sample.tracks[name][slot].view(np.uint32) == want.view(np.uint32)).all(), (slot, name)
        vx, vy = (np.array([s[f] for s in states], np.float32).astype(np.float64) for f in (9, 10))
        speed = np.where(valid, np.hypot(vx, vy), -1).astype(np.float32)
        assert np.array_equal(sample.tracks["speed"][slot], speed)
    # Roadgraph: every non-polygon feature's points, in record order, then dir = unit step to the next.
    expected_xyz, expected_id = [], []
    for f, _, v in top:
        if f != 8:
            continue
        feature = _ref_fields(v)
        fid = next(w for g, _, w in feature if g == 1)
        kind, body = next((g, w) for g, _, w in feature if g != 1)
        if kind in (3, 4, 5):
            pts = [_ref_point(w) for g, _, w in _ref_fields(body) if g == (8 if kind == 3 else 2)]
        elif kind == 7:
            pts = [_ref_point(next(w for g, _, w in _ref_fields(body) if g == 2))]
        else:
            pts = None  # a polygon: its ring is resampled (checked by the hand-built tests)
        n = int((sample.rg_id == fid).sum())
        if pts is not None:
            assert n == len(pts), fid
            expected_xyz += pts
            expected_id += [fid] * n
    keep = np.isin(sample.rg_type, [18, 19], invert=True)
    assert np.array_equal(sample.rg_id[keep], np.array(expected_id))
    assert np.array_equal(sample.rg_xyz[keep], np.array(expected_xyz, np.float32))
    # Traffic lights at step 10, in record order.
    step10 = [v for f, _, v in top if f == 7][10]
    lights = [dict((g, w) for g, _, w in _ref_fields(ls)) for _, _, ls in _ref_fields(step10)]
    assert sample.tl["id"][10, :12].tolist() == [ls[1] for ls in lights]
    assert sample.tl["state"][10, :12].tolist() == [ls.get(2, 0) for ls in lights]
    assert np.array_equal(sample.tl["x"][10, :12], np.array([_ref_point(ls[3])[0] for ls in lights], np.float32))
    assert (sample.tl["id"][:, 12:] == -1).all() and (sample.tl["valid"][:, 12:] == 0).all()


def test_a_capacity_keeps_the_points_nearest_the_sdc_in_their_order(sample):
    fitted = fit_roadgraph(sample, 20_000)
    centre = np.array([sample.tracks["x"][3, 10], sample.tracks["y"][3, 10]], np.float64)
    dist = np.hypot(*(sample.rg_xyz[:, :2].astype(np.float64) - centre).T)
    nearest = np.sort(np.argsort(dist, kind="stable")[:20_000])
    assert np.array_equal(fitted.rg_xyz, sample.rg_xyz[nearest])
    assert np.array_equal(fitted.rg_dir, sample.rg_dir[nearest])  # dir as in the full polyline
    assert dist[nearest].max() <= np.delete(dist, nearest).min()
    padded = fit_roadgraph(sample, 30_000)
    assert padded.rg_id.shape == (30_000,) and int(padded.rg_valid.sum()) == 20_574
    assert (padded.rg_id[20_574:] == -1).all() and (padded.rg_xyz[20_574:] == -1).all()


def _rows(store, split="val"):
    shard = ScenarioStore(store).manifest["splits"][split]["shards"][0]["path"]
    table = pq.read_table(store / shard)
    return table.drop_columns(["source_file", "source_record"])


def test_the_sample_round_trips_through_our_tf_example_writer(sample, womd_scenario_sample, tmp_path):
    """Scenario -> store, and Scenario -> WomdScenario -> our tf.Example writer -> store: the same rows."""
    direct = tmp_path / "direct"
    run(IngestConfig(sources=(str(womd_scenario_sample),), out=direct, split="val"))
    example = tmp_path / "as_example.tfrecord"
    with TFRecordWriter(example) as w:
        w.write(encode_scenario(fit_roadgraph(sample, 30_000)))
    via = tmp_path / "via"
    run(IngestConfig(sources=(str(example),), out=via, split="val"))
    assert _rows(direct).equals(_rows(via))
    for store, kind in ((direct, "scenario"), (via, "tf_example")):
        dataset = ScenarioStore(store).manifest["splits"]["val"]["dataset"]
        assert dataset["formats"] == {kind: 1}
        assert dataset["capacity"] == 30_000 and dataset["womd_version"] == "v1.2+"


def test_the_store_capacity_is_an_option_and_recorded(womd_scenario_sample, tmp_path):
    out = tmp_path / "s20"
    res = CliRunner().invoke(app, ["ingest", str(womd_scenario_sample), "--out", str(out), "--split", "val",
                                   "--roadgraph-points", "20000"])  # fmt: skip
    assert res.exit_code == 0, res.output
    s = ScenarioStore(out).load("val", ["637f20cafde22ff8"])
    assert s.roadgraph.xyz.shape == (1, 20_000, 3)
    assert ScenarioStore(out).manifest["splits"]["val"]["dataset"]["womd_version"] == "v1.0-v1.1"
    res = CliRunner().invoke(app, ["inspect", str(out)])
    assert "20000 roadgraph points per scenario (WOMD v1.0-v1.1)" in res.output


# ------------------------------------------------------------------------------ hand-built fixtures


def _moving(x0: float, y0: float, vx: float = 1.0, valid=lambda t: True) -> list[bytes]:
    return [sk.state(x=x0 + 0.1 * vx * t, y=y0, vx=vx, valid=valid(t)) for t in range(91)]


def _edge(fid=100) -> bytes:
    return sk.map_feature(fid, "road_edge", sk.line([(-50.0, -5.0), (50.0, -5.0)], 1))


def test_slot_order_caps_and_defaults():
    tracks = [
        sk.track(10, 1, _moving(30.0, 0.0)),  # 0: far
        sk.track(11, 1, _moving(5.0, 0.0)),  # 1: near
        sk.track(12, 2, _moving(2.0, 0.0, valid=lambda t: t != 10)),  # 2: nearest, but invalid at t = 10
        sk.track(13, 1, _moving(0.0, 0.0)),  # 3: the SDC
        sk.track(14, 3, _moving(50.0, 0.0)),  # 4: of interest
        sk.track(15, 1, _moving(10.0, 0.0)),  # 5: to predict
    ]
    data = sk.scenario("hand", tracks, sdc=3, maps=[_edge()], predict=[(5, 2)], interest=[14])
    s = decode_scenario_proto(data, "x", max_objects=5)
    assert s.object_id.tolist() == [15.0, 13.0, 14.0, 11.0, 10.0]  # predict, SDC, interest, by distance
    assert s.sdc_index == 1 and s.tracks_to_predict.tolist() == [1, 0, 0, 0, 0]
    assert s.objects_of_interest.tolist() == [0, 0, 1, 0, 0] and s.difficulty_level.tolist() == [2, 0, 0, 0, 0]
    full = decode_scenario_proto(data, "x")
    assert full.object_id[:7].tolist() == [15.0, 13.0, 14.0, 11.0, 10.0, 12.0, -1.0]  # invalid-now last, then empty
    assert full.valid[5, 10] == 0 and full.tracks["x"][5, 10] == -1 and full.timestamp_micros[5, 10] == -1
    assert full.timestamp_micros[0, :3].tolist() == [0, 100_000, 200_000]
    assert full.tracks["vel_yaw"][0, 0] == 0.0 and full.tracks["speed"][0, 0] == 1.0
    assert (full.tl["valid"] == 0).all() and (full.tl["id"] == -1).all()  # no dynamic map states


def test_map_feature_types_polygon_rings_and_dirs():
    square = [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)]
    maps = [
        sk.map_feature(1, "lane", sk.lane([(0.0, 0.0), (0.5, 0.0), (1.0, 0.0)], lane_type=1)),
        sk.map_feature(2, "road_line", sk.line([(0.0, 1.0), (0.0, 2.0)], 7)),  # solid double yellow
        sk.map_feature(3, "road_line", sk.line([(0.0, 3.0), (0.0, 4.0)], 0)),  # unknown line
        sk.map_feature(4, "road_edge", sk.line([(0.0, 5.0), (1.0, 5.0)], 2)),  # median
        sk.map_feature(5, "road_edge", sk.line([(0.0, 6.0), (1.0, 6.0)], 0)),  # unknown edge
        sk.map_feature(6, "stop_sign", sk.stop_sign(3.0, 3.0)),
        sk.map_feature(7, "crosswalk", sk.polygon(square)),
        sk.map_feature(8, "speed_bump", sk.polygon(square)),
        sk.map_feature(9, "driveway", sk.polygon(square)),
    ]
    tracks = [sk.track(1, 1, _moving(0.0, 0.0))]
    s = decode_scenario_proto(sk.scenario("maps", tracks, sdc=0, maps=maps), "x")
    per_id = {int(i): sorted(set(s.rg_type[s.rg_id == i].tolist())) for i in np.unique(s.rg_id)}
    assert per_id == {1: [1], 2: [12], 3: [5], 4: [16], 5: [14], 6: [17], 7: [18], 8: [19], 9: [20]}
    lane = s.rg_id == 1
    assert s.rg_dir[lane].tolist() == [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    ring = s.rg_xyz[s.rg_id == 7][:, :2].astype(np.float64)
    # The closed ring: every vertex, steps of at most 0.5 m on the boundary, back to the start.
    assert ring[0].tolist() == [0.0, 0.0] and ring[-1].tolist() == [0.0, 0.0]
    assert len(ring) == 13  # perimeter 6 m in 0.5 m steps, plus the closing point
    steps = np.linalg.norm(np.diff(ring, axis=0), axis=1)
    assert steps.max() <= 0.5 + 1e-6
    for v in square:
        assert np.isclose(ring, v).all(axis=1).any()
    ring_dir = s.rg_dir[s.rg_id == 7]
    assert (ring_dir[-1] == 0).all() and np.allclose(np.linalg.norm(ring_dir[:-1], axis=1), 1)
    assert s.rg_xyz[s.rg_id == 6].tolist() == [[3.0, 3.0, 0.0]]


def test_lane_states_and_unusual_field_layouts():
    # States with fields in another order or missing (the per-field path) decode like standard ones.
    odd = [sk.vfield(11, 1) + sk.dfield(3, 2.0) + sk.dfield(2, 1.0 + 0.1 * t) + sk.ffield(9, 1.0) for t in range(91)]
    tracks = [sk.track(1, 1, _moving(0.0, 0.0)), sk.track(2, 1, odd)]
    lights = [[sk.lane_state(100 + k, k % 9, (float(k), 1.0)) for k in range(20)] for _ in range(91)]
    s = decode_scenario_proto(sk.scenario("tl", tracks, sdc=0, maps=[_edge()], dynamic=lights), "x")
    slot = int(np.flatnonzero(s.object_id == 2)[0])
    assert s.tracks["x"][slot, :2].tolist() == [1.0, np.float32(1.1)] and s.tracks["y"][slot, 0] == 2.0
    assert s.tracks["length"][slot, 0] == 0.0  # unset: protobuf's default
    assert s.tl["id"][10].tolist() == list(range(100, 116))  # 20 lane states, the first 16 kept
    assert s.tl["state"][10].tolist() == [k % 9 for k in range(16)]
    assert s.tl["x"][10].tolist() == [float(k) for k in range(16)] and (s.tl["valid"] == 1).all()


def _bad(**changes) -> bytes:
    tracks = changes.pop("tracks", [sk.track(1, 1, _moving(0.0, 0.0)), sk.track(2, 1, _moving(9.0, 0.0))])
    return sk.scenario("bad", tracks, **({"sdc": 0, "maps": [_edge()]} | changes))


@pytest.mark.parametrize(
    ("data", "field"),
    [
        (_bad(sdc=5), "sdc_track_index"),
        (_bad(tracks=[sk.track(1, 1, _moving(0.0, 0.0, valid=lambda t: t != 10))]), "sdc_track_index"),
        (_bad(tracks=[sk.track(1, 1, _moving(0.0, 0.0)[:90])]), "tracks[0].states"),
        (_bad(tracks=[sk.track(1, 1, _moving(0.0, 0.0)), sk.track(2, 1, [sk.state(x=math.nan)] * 91)]),
         "tracks[1].states"),
        (_bad(steps=90), "timestamps_seconds"),
        (_bad(tracks=[sk.track(1, 1, [sk.state(x=1e39)] * 91)]), "tracks[0].states"),
        (_bad(current=11), "current_time_index"),
        (_bad(maps=[]), "map_features"),
        (_bad(predict=[(7, 1)]), "tracks_to_predict[0]"),
        (_bad(dynamic=[[sk.lane_state(1, 4, (0.0, 0.0))]] * 5), "dynamic_map_states"),
        (_bad(maps=[sk.map_feature(1, "crosswalk", sk.polygon([(0.0, 0.0), (math.inf, 1.0), (1.0, 1.0)]))]),
         "map_features[0]"),
        (_bad(maps=[_edge(), sk.map_feature(2, "driveway", sk.polygon([(0.0, 0.0), (1e9, 0.0), (0.0, 1.0)]))]),
         "map_features[1]"),
    ],
)  # fmt: skip
def test_bad_scenarios_name_the_field(data, field):
    with pytest.raises(InputError) as err:
        decode_scenario_proto(data, "x")
    assert err.value.feature == field


def test_a_bad_scenario_in_a_file_is_one_line_and_exit_code_2(tmp_path):
    path = tmp_path / "bad.tfrecord"
    with TFRecordWriter(path) as w:
        w.write(_bad())
        w.write(_bad(sdc=5))
    res = CliRunner().invoke(app, ["ingest", str(path), "--out", str(tmp_path / "store")])
    assert res.exit_code == 2
    line = res.output.strip()
    assert "\n" not in line and "bad.tfrecord" in line and "record 1" in line and "sdc_track_index" in line
    assert not (tmp_path / "store").exists()


@pytest.mark.slow
def test_a_30000_point_store_works_through_every_stage(womd_scenario_sample, tmp_path):
    """The Scenario sample at WOMD v1.2+'s capacity, with a driveway added: tokenise, one IL step,
    reactive evaluation with that checkpoint, embedding, and a rendered scene with every type."""
    ((_, data),) = list(iter_records(womd_scenario_sample))
    square = [(-7790.0, -6690.0), (-7785.0, -6690.0), (-7785.0, -6686.0), (-7790.0, -6686.0)]
    with_driveway = data + sk.lfield(8, sk.map_feature(999_999, "driveway", sk.polygon(square)))
    source = tmp_path / "v12.tfrecord"
    with TFRecordWriter(source) as w:
        w.write(with_driveway)
    store = tmp_path / "store"
    for split in ("train", "val"):
        res = CliRunner().invoke(app, ["ingest", str(source), "--out", str(store), "--split", split])
        assert res.exit_code == 0, res.output
    s = ScenarioStore(store).load("val", ["637f20cafde22ff8"])
    assert s.roadgraph.xyz.shape == (1, 30_000, 3) and 20 in s.roadgraph.type[0].tolist()
    run = tmp_path / "il"
    steps = [
        ["train", "--store", str(store), "--out", str(run), "--preset", "tiny", "--batch-size", "16", "--epochs", "1",
         "--stop-after-steps", "1", "--val-every", "0", "--device", "cpu"],
        ["eval", "--store", str(store), "--planners", str(run / "checkpoint"), "--agents", "reactive", "--out",
         str(tmp_path / "eval"), "--device", "cpu"],
        ["embed", "--checkpoint", str(run / "checkpoint"), "--store", str(store), "--out", str(tmp_path / "emb"),
         "--device", "cpu"],
        ["render", "scenes", str(store), "--out", str(tmp_path / "png")],
    ]  # fmt: skip
    for argv in steps:
        res = CliRunner().invoke(app, argv)
        assert res.exit_code == 0, (argv[0], res.output)
    assert (tmp_path / "png" / "637f20cafde22ff8.png").stat().st_size > 10_000
    assert pq.read_table(tmp_path / "eval" / "episodes.parquet").num_rows == 1


def test_a_damaged_scenario_is_reported_as_one(sample_bytes):
    from pipeline.womd.record_formats import decode_record

    with pytest.raises(InputError, match="not a well-formed Scenario proto"):
        decode_record(sample_bytes[:5000], "x", None)


def test_runs_of_any_length_cover_exactly_the_repeated_entries():
    """`_message` steps over runs of equal-length entries with strided slices; the entries it
    reports must be exactly those a field-by-field walk finds, in order, whatever the lengths."""
    from pipeline.womd.example_proto import iter_fields
    from pipeline.womd.scenario_proto import _expand, _message

    rng = np.random.default_rng(3)
    sizes = [59] * 300 + [11] * 5 + [59, 11, 59] + [0, 0] + [200] * 3 + [11] * 600 + [127, 128, 1]
    parts = [sk.vfield(1, 7), sk.vfield(2, 300)]
    for k, size in enumerate(sizes):
        parts.append(sk.lfield(3, bytes(rng.integers(0, 256, size, dtype=np.uint8))))
        if k in (150, 304, 900):
            parts.append(sk.vfield(2, k))  # another field between the entries ends a run
    buf = b"".join(parts)
    other, runs = _message(buf, 0, len(buf), 3)
    starts, lengths = _expand(runs)
    reference = [(v[0], v[1] - v[0]) for f, w, v in iter_fields(buf, 0, len(buf)) if f == 3 and w == 2]
    assert list(zip(starts.tolist(), lengths.tolist(), strict=True)) == reference
    assert [v for _, v in other[2]] == [300, 150, 304, 900] and [v for _, v in other[1]] == [7]
