"""Bad input built from the shared real WOMD record: every case is one `error:` line naming the file
(and the record's feature where there is one), exit code 2, no traceback, and the existing store
unchanged (issue 11, part 2). Damaged records, bad ingest options, and a store ingested from the
real record whose shard or manifest is then broken, read by every stage that reads a store."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from procedural import write_scenarios
from typer.testing import CliRunner

from cli import app
from pipeline.womd.example_proto import Feature, decode_example, encode_example
from pipeline.womd.tfrecord import TFRecordWriter, iter_records

runner = CliRunner()


@pytest.fixture(scope="module")
def record(womd_sample) -> bytes:
    ((_, data),) = list(iter_records(womd_sample))
    return bytes(data)


@pytest.fixture
def store(tmp_path) -> Path:
    good = write_scenarios(tmp_path / "good.tfrecord", 3, seed=3, prefix="good")
    out = tmp_path / "store"
    assert runner.invoke(app, ["ingest", str(good), "--out", str(out), "--split", "val"]).exit_code == 0
    return out


def _tree(store: Path) -> dict[str, str]:
    return {
        str(p.relative_to(store)): hashlib.sha256(p.read_bytes()).hexdigest() for p in store.rglob("*") if p.is_file()
    }


def _framed(path: Path, records: list[bytes]) -> Path:
    with TFRecordWriter(path) as w:
        for r in records:
            w.write(r)
    return path


def _edited(record: bytes, edit: Callable[[dict[str, Feature]], None]) -> bytes:
    features = decode_example(record)
    edit(features)
    return encode_example(features)


def _set(name: str, fn: Callable[[np.ndarray], np.ndarray]):
    def edit(features: dict[str, Feature]) -> None:
        features[name] = Feature(features[name].kind, fn(np.array(features[name].value)))

    return edit


def _nan_in_sdc(features: dict[str, Feature]) -> None:
    sdc = int(np.flatnonzero(np.asarray(features["state/is_sdc"].value) > 0)[0])
    x = np.array(features["state/current/x"].value, dtype=np.float32)
    x[sdc] = np.nan
    features["state/current/x"] = Feature("float", x)


def _sdcs(count: int):
    def edit(features: dict[str, Feature]) -> None:
        flags = np.zeros(len(features["state/is_sdc"].value), np.int64)
        flags[:count] = 1
        features["state/is_sdc"] = Feature("int64", flags)

    return edit


def _drop(name: str):
    def edit(features: dict[str, Feature]) -> None:
        del features[name]

    return edit


def _as_int(name: str):
    def edit(features: dict[str, Feature]) -> None:
        features[name] = Feature("int64", np.asarray(features[name].value).astype(np.int64))

    return edit


# name -> (file bytes from the real record, the words the error line must contain)
def _cases(record: bytes) -> dict[str, tuple[bytes | Callable[[Path], Path], list[str]]]:
    one = lambda rec: lambda p: _framed(p, [rec])  # noqa: E731
    flipped_data = bytearray(_frame(record))
    flipped_data[100] ^= 0xFF
    flipped_len = bytearray(_frame(record))
    flipped_len[0] ^= 0x01
    return {
        "flipped data byte": (bytes(flipped_data), ["record 0", "crc"]),
        "flipped length byte": (bytes(flipped_len), ["record 0"]),
        "truncated in half": (_frame(record)[: len(record) // 2], ["record 0", "truncated"]),
        "truncated footer": (_frame(record)[:-3], ["record 0", "truncated"]),
        "short feature": (one(_edited(record, _set("state/current/x", lambda v: v[:-1]))), ["state/current/x"]),
        "int feature for float": (one(_edited(record, _as_int("state/current/x"))), ["state/current/x"]),
        "NaN in a valid object": (one(_edited(record, _nan_in_sdc)), ["state/current/x", "non-finite"]),
        "no SDC": (one(_edited(record, _sdcs(0))), ["state/is_sdc"]),
        "two SDCs": (one(_edited(record, _sdcs(2))), ["state/is_sdc"]),
        "missing roadgraph": (one(_edited(record, _drop("roadgraph_samples/xyz"))), ["roadgraph_samples/xyz"]),
        "valid flag 2": (one(_edited(record, _set("state/current/valid", lambda v: v * 2))), ["state/current/valid"]),
        "no valid roadgraph point": (
            one(_edited(record, _set("roadgraph_samples/valid", np.zeros_like))),
            ["roadgraph_samples/valid"],
        ),
        "not a tf.Example": (one(b"\x0a\x05hello\xff\xff\xff"), ["record 0"]),
        "empty file": (b"", ["empty file"]),
        "random bytes": (np.random.default_rng(0).bytes(5000), []),
    }


def _frame(record: bytes) -> bytes:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        return _framed(Path(d) / "r.tfrecord", [record]).read_bytes()


CASES = [
    "flipped data byte", "flipped length byte", "truncated in half", "truncated footer", "short feature",
    "int feature for float", "NaN in a valid object", "no SDC", "two SDCs", "missing roadgraph", "valid flag 2",
    "no valid roadgraph point", "not a tf.Example", "empty file", "random bytes",
]  # fmt: skip


@pytest.mark.parametrize("case", CASES)
def test_a_bad_record_is_one_line_and_changes_nothing(record, store, tmp_path, case):
    content, words = _cases(record)[case]
    path = tmp_path / "bad.tfrecord"
    if callable(content):
        content(path)
    else:
        path.write_bytes(content)
    before = _tree(store)
    for split in ("train", "val"):  # a new split, and the split the store already has
        res = runner.invoke(app, ["ingest", str(path), "--out", str(store), "--split", split])
        assert res.exit_code == 2, (case, res.output)
        err = res.stderr.strip()
        assert err.startswith("error: ") and len(err.splitlines()) == 1 and "Traceback" not in res.output, err
        if split == "train":
            assert "bad.tfrecord" in err, err
            for word in words:
                assert word.lower() in err.lower(), (case, err)
        assert _tree(store) == before, case


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--records-per-shard", "0"], "--records-per-shard"),
        (["--workers", "0"], "--workers"),
        (["--compression", "zstd"], "--compression"),
        (["--split", "dev"], "unknown split 'dev'"),
        (["--shard-index", "3", "--num-shards", "2"], "--shard-index"),
        (["--compression", "gzip"], "bad.tfrecord"),
        (["--no-such-option"], "No such option"),
    ],
)
def test_bad_options_are_one_line_and_change_nothing(record, store, tmp_path, args, needle):
    path = _framed(tmp_path / "bad.tfrecord", [record])  # a good record: only the option is wrong
    before = _tree(store)
    res = runner.invoke(app, ["ingest", str(path), "--out", str(store), *args])
    err = res.stderr.strip()
    assert res.exit_code == 2 and err.startswith("error: ") and len(err.splitlines()) == 1, (args, res.output)
    assert needle in err and "Traceback" not in res.output, err
    assert _tree(store) == before


@pytest.fixture
def womd_store(womd_sample, tmp_path) -> Path:
    """A store of the real scenario alone (split val, one shard)."""
    out = tmp_path / "womd_store"
    res = runner.invoke(app, ["ingest", str(womd_sample), "--out", str(out), "--split", "val"])
    assert res.exit_code == 0, res.output
    return out


def _store_readers(store: Path, tmp_path: Path) -> list[list[str]]:
    return [
        ["inspect", str(store), "--verify"],
        ["eval", "--store", str(store), "--split", "val", "--out", str(tmp_path / "ev"), "--device", "cpu"],
        ["sample", "--store", str(store), "--split", "val", "--k", "1", "--out", str(tmp_path / "s.json")],
    ]


def _inside_column(shard: Path, name: str) -> int:
    """A byte offset in the middle of column `name`'s pages (a column every reader needs)."""
    group = pq.read_metadata(shard).row_group(0)
    (col,) = (group.column(i) for i in range(group.num_columns) if group.column(i).path_in_schema == name)
    return col.data_page_offset + col.total_compressed_size // 2


def _damage_shard(store: Path, damage: str) -> Path:
    (shard,) = sorted((store / "scenarios" / "split=val").glob("*.parquet"))
    if damage == "truncated":
        shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    elif damage in ("flipped data byte", "flipped footer length"):
        data = bytearray(shard.read_bytes())
        data[_inside_column(shard, "traj_x") if damage == "flipped data byte" else -6] ^= 0xFF  # page / footer size
        shard.write_bytes(bytes(data))
    elif damage == "missing":
        shard.unlink()
    else:
        shard.write_bytes(np.random.default_rng(1).bytes(4096))
    return shard


def _edit_manifest(store: Path, edit: Callable[[dict], object]) -> None:
    path = store / "manifest.json"
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))


STORE_DAMAGE = {
    "truncated shard": (lambda s: _damage_shard(s, "truncated"), "{shard}"),
    "flipped data byte": (lambda s: _damage_shard(s, "flipped data byte"), "{shard}"),
    "flipped footer length": (lambda s: _damage_shard(s, "flipped footer length"), "{shard}"),
    "missing shard": (lambda s: _damage_shard(s, "missing"), "{shard}"),
    "random shard bytes": (lambda s: _damage_shard(s, "random"), "{shard}"),
    "empty manifest": (lambda s: _edit_manifest(s, lambda m: {}), "not an ecd scenario store manifest"),
    "manifest a list": (lambda s: _edit_manifest(s, lambda m: [m]), "not an ecd scenario store manifest"),
    "future schema": (lambda s: _edit_manifest(s, lambda m: {**m, "schema_version": 99}), "schema version 99"),
    "foreign format": (lambda s: _edit_manifest(s, lambda m: {**m, "format": "other"}), "format 'other'"),
    "split without count": (
        lambda s: _edit_manifest(s, lambda m: {**m, "splits": {"val": {"shards": []}}}),
        "field 'num_scenarios' missing",
    ),
    "manifest not JSON": (lambda s: (s / "manifest.json").write_text("{ not json") and None, "manifest.json"),
}


@pytest.mark.slow  # 11 cases x 3 commands, each loading the real scenario (~10 s)
@pytest.mark.parametrize("case", list(STORE_DAMAGE))
def test_a_broken_store_of_the_real_record_is_one_line_for_every_reader(womd_store, tmp_path, case):
    damage, needle = STORE_DAMAGE[case]
    shard = damage(womd_store)
    needle = needle.format(shard=shard)
    before = _tree(womd_store)
    readers = _store_readers(womd_store, tmp_path)
    if case == "flipped data byte":  # damage inside traj_x: only the readers of that column can see it
        readers = [r for r in readers if r[0] != "sample"]  # (random sampling reads the scenario ids alone)
    for args in readers:
        res = runner.invoke(app, args)
        err = res.stderr.strip()
        assert res.exit_code == 2, (case, args[0], res.output)
        assert err.startswith("error: ") and len(err.splitlines()) == 1 and "Traceback" not in res.output, err
        assert needle in err, (case, args[0], err)
        if shard is not None:
            assert "split 'val'" in err and "ecd ingest" in err, err
        assert _tree(womd_store) == before, (case, args[0])
    assert not (tmp_path / "ev").exists() and not (tmp_path / "s.json").exists()


def test_inspect_verify_passes_a_sound_store_and_reads_every_byte(womd_store):
    res = runner.invoke(app, ["inspect", str(womd_store), "--verify"])
    assert res.exit_code == 0, res.output
    assert "verified 1 shards, 1 scenarios" in res.stdout
