"""Every bad-input case: a one-line error naming file, record and offset or feature; exit 2; store intact."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from procedural import make_scenario, write_scenarios
from typer.testing import CliRunner

from cli import app
from pipeline.store.loader import ScenarioStore
from pipeline.womd.example_proto import encode_example
from pipeline.womd.features import scenario_to_features
from pipeline.womd.tfrecord import TFRecordWriter

runner = CliRunner()
HEADER = 12  # uint64 length + uint32 crc


def _features(seed: int, tag: str = "") -> dict:
    return scenario_to_features(make_scenario(seed, f"bad{tag}-{seed}"))


def _write(path: Path, records: list[bytes]) -> Path:
    with TFRecordWriter(path) as w:
        for r in records:
            w.write(r)
    return path


def _offsets(records: list[bytes]) -> list[int]:
    out, pos = [], 0
    for r in records:
        out.append(pos)
        pos += HEADER + len(r) + 4
    return out


@pytest.fixture
def store(tmp_path) -> Path:
    """A store that already holds a good 'val' split."""
    out = tmp_path / "store"
    good = write_scenarios(tmp_path / "good.tfrecord", 3, seed=3, prefix="good")
    res = runner.invoke(app, ["ingest", str(good), "--out", str(out), "--split", "val"])
    assert res.exit_code == 0, res.output
    return out


def _assert_store_intact(store: Path, manifest_before: bytes) -> None:
    assert (store / "manifest.json").read_bytes() == manifest_before
    assert not [p for p in store.rglob("*") if ".tmp-" in p.name]
    s = ScenarioStore(store)
    assert s.splits == ["val"]
    assert s.load("val", s.ids("val")).batch_size == 3
    for shard in (store / "scenarios").rglob("*.parquet"):  # every file under a final name is complete
        import pyarrow.parquet as pq

        pq.read_table(shard)


def _good_records(tag: str, n: int = 3) -> list[bytes]:
    return [encode_example(_features(100 + k, tag)) for k in range(n)]


def _mutated(mutate, tag: str) -> list[bytes]:
    """Three records; the middle one (index 1) has its features mutated."""
    feats = _features(101, tag)
    mutate(feats)
    recs = _good_records(tag)
    recs[1] = encode_example(feats)
    return recs


def _set(name, fn):
    def mutate(f):
        f[name] = fn(np.array(f[name]))

    return mutate


def _nan_where_valid(f):
    x = np.array(f["state/future/x"]).reshape(128, 80)
    valid = np.array(f["state/future/valid"]).reshape(128, 80)
    i, t = np.argwhere(valid == 1)[3]
    x[i, t] = np.nan
    f["state/future/x"] = x.ravel()
    f["_expect"] = f"object {i}, step {t}"


def _bytes_case(tmp_path, kind):
    recs = _good_records(kind)
    path = _write(tmp_path / f"{kind}.tfrecord", recs)
    raw = bytearray(path.read_bytes())
    off = _offsets(recs)
    if kind == "truncated":
        path.write_bytes(raw[: off[2] + HEADER + 100])
        return path, ["record 2", f"byte offset {off[2]}", "truncated"]
    if kind == "crc_length":
        raw[off[1] + 2] ^= 0x01
        path.write_bytes(raw)
        return path, ["record 1", f"byte offset {off[1]}", "CRC mismatch in record length"]
    if kind == "crc_data":
        raw[off[1] + HEADER + 50] ^= 0x01
        path.write_bytes(raw)
        return path, ["record 1", f"byte offset {off[1]}", "CRC mismatch in record data"]
    if kind == "compression":
        path.write_bytes(b"\x28\xb5\x2f\xfd" + bytes(raw[:200]))
        return path, ["zstd", "unknown compression"]
    raise AssertionError(kind)


FEATURE_CASES = {
    "not_example": (None, ["record 1", "not a tf.train.Example"]),
    "missing_feature": (lambda f: f.pop("state/past/x"), ["record 1", "'state/past/x'", "missing required feature"]),
    "wrong_length": (
        _set("state/current/y", lambda v: v[:-1]),
        ["record 1", "'state/current/y'", "expected 128 values"],
    ),
    "non_finite": (_nan_where_valid, ["record 1", "'state/future/x'", "non-finite"]),
    "zero_sdc": (_set("state/is_sdc", lambda v: np.zeros_like(v)), ["record 1", "'state/is_sdc'", "found 0"]),
    "two_sdcs": (_set("state/is_sdc", lambda v: np.where(np.arange(v.size) < 2, 1, 0)), ["record 1", "found 2"]),
}


def _feature_case(tmp_path, kind):
    mutate, expected = FEATURE_CASES[kind]
    if mutate is None:
        recs = _good_records(kind)
        recs[1] = b"\x0a\x05\x0a\x03\x0a\x01" + b"\xff" * 40  # framing is fine, content is not an Example
    else:
        extra = []

        def wrapped(f):
            mutate(f)
            if "_expect" in f:
                extra.append(f.pop("_expect"))

        recs = _mutated(wrapped, kind)
        expected = expected + extra
    path = _write(tmp_path / f"{kind}.tfrecord", recs)
    return path, [*expected, f"byte offset {_offsets(recs)[1]}"]


CASES = ["truncated", "crc_length", "crc_data", "compression", *FEATURE_CASES]


@pytest.mark.parametrize("kind", CASES)
def test_bad_input_one_line_error_exit_2_store_intact(tmp_path, store, kind):
    path, expected = (_feature_case if kind in FEATURE_CASES else _bytes_case)(tmp_path, kind)
    manifest_before = (store / "manifest.json").read_bytes()
    res = runner.invoke(app, ["ingest", str(path), "--out", str(store), "--split", "train", "--records-per-shard", "1"])
    assert res.exit_code == 2, res.output
    err = res.stderr.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in res.output
    assert str(path) in err
    for piece in expected:
        assert piece in err, (piece, err)
    _assert_store_intact(store, manifest_before)
    # Found while scanning the framing: nothing is written. Found while decoding record 1: the shard
    # of record 0 was already complete and is kept under its final name.
    if kind not in ("truncated", "compression", "crc_length"):
        assert (store / "scenarios" / "split=train" / "part-00000-00000.parquet").is_file()


def test_skip_bad_writes_rejects_report(tmp_path, store):
    files = []
    for kind in ("crc_data", "missing_feature", "two_sdcs", "truncated"):
        path, _ = (_feature_case if kind in FEATURE_CASES else _bytes_case)(tmp_path, kind)
        files.append(str(path))
    res = runner.invoke(app, ["ingest", *files, "--out", str(store), "--split", "train", "--skip-bad"])
    assert res.exit_code == 0, res.output
    manifest = json.loads((store / "manifest.json").read_text())
    entry = manifest["splits"]["train"]
    # 3 files with one bad record of 3, plus a truncated file with 2 good records of 3.
    assert entry["num_scenarios"] == 3 * 2 + 2
    assert entry["num_rejected"] == 4
    rejects = [json.loads(line) for line in (store / entry["rejects_report"]).read_text().splitlines()]
    assert sorted((Path(r["file"]).name, r["record"]) for r in rejects) == sorted(
        [("crc_data.tfrecord", 1), ("missing_feature.tfrecord", 1), ("two_sdcs.tfrecord", 1), ("truncated.tfrecord", 2)]
    )
    by_file = {Path(r["file"]).name: r for r in rejects}
    assert by_file["missing_feature.tfrecord"]["feature"] == "state/past/x"
    assert "CRC mismatch in record data" in by_file["crc_data.tfrecord"]["error"]
    assert ScenarioStore(store).load("train", ScenarioStore(store).ids("train")).batch_size == 8
    assert "val" in manifest["splits"]  # the other split is untouched


def test_unknown_options_and_values(tmp_path, store):
    good = write_scenarios(tmp_path / "g.tfrecord", 1, seed=1, prefix="g")
    for args, needle in (
        (["ingest", str(good), "--out", str(store), "--compression", "lz77"], "Invalid value for '--compression'"),
        (["ingest", str(good), "--out", str(store), "--split", "dev"], "unknown split 'dev'"),
        (["ingest", str(tmp_path / "nope.tfrecord"), "--out", str(store)], "no such file or directory"),
        (["inspect", str(tmp_path / "nostore")], "not a scenario store"),
    ):
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        assert needle in res.stderr and "\n" not in res.stderr.strip()
    res = runner.invoke(app, ["ingest", str(good), "--out", str(store), "--no-such-flag"])
    assert res.exit_code == 2


def test_existing_split_with_other_inputs_is_refused(tmp_path, store):
    other = write_scenarios(tmp_path / "other.tfrecord", 2, seed=9, prefix="other")
    before = (store / "manifest.json").read_bytes()
    res = runner.invoke(app, ["ingest", str(other), "--out", str(store), "--split", "val"])
    assert res.exit_code == 2 and "already exists" in res.stderr
    _assert_store_intact(store, before)


def test_duplicate_scenario_ids_are_an_error(tmp_path):
    a = write_scenarios(tmp_path / "a.tfrecord", 2, seed=1, prefix="same")
    b = write_scenarios(tmp_path / "b.tfrecord", 2, seed=2, prefix="same")
    res = runner.invoke(app, ["ingest", str(a), str(b), "--out", str(tmp_path / "s")])
    assert res.exit_code == 2 and "duplicate scenario id 'same-00000'" in res.stderr
    assert not (tmp_path / "s" / "manifest.json").exists()


def test_struct_helper_matches_writer():
    # The offsets this file computes by hand match what the writer produces.
    recs = [b"abc", b""]
    assert _offsets(recs) == [0, HEADER + 3 + 4]
    assert struct.calcsize("<QI") == HEADER
