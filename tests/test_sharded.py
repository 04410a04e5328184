"""Sharded `ecd eval` / `ecd embed` and `ecd merge`: the merged shards are the single run's output
(tables, summaries, embeddings equal; only the timings differ), merge refuses incomplete or
mismatched parts, and bad shard options are one line with exit code 2."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cli import app
from pipeline.store.embeddings import read_embeddings
from pipeline.store.sharding import Shard, resolve_shard
from pipeline.util.input_error import InputError
from pipeline.util.outdir import LOCK_NAME

runner = CliRunner()
TIMING_KEYS = {"seconds", "episodes_per_s"}  # the only fields a merge cannot reproduce (documented)


def _ok(args, env=None):
    res = runner.invoke(app, args, env=env)
    assert res.exit_code == 0, res.output
    return res


def _one_line_error(args, message):
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1, res.output
    return res


def _files(root):
    """The output's files (its writer lock, pipeline/util/outdir.py LOCK_NAME, is not part of it)."""
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file() and p.name != LOCK_NAME)


def _json(path):
    return json.loads(path.read_text())


# --------------------------------------------------------------------------- selection


@pytest.mark.parametrize(("n", "block", "count"), [(6, 2, 3), (12, 5, 3), (44097, 64, 7), (10, 1, 10), (7, 3, 2)])
def test_shards_tile_the_ids_at_block_boundaries(n, block, count):
    spans = [Shard(i, count).span(n, block, "blocks") for i in range(count)]
    assert [i for s in spans for i in s] == list(range(n))  # in order, each id once
    assert all(s.start % block == 0 and len(s) > 0 for s in spans)
    blocks = [len(Shard(i, count).blocks(-(-n // block), "blocks")) for i in range(count)]
    assert max(blocks) - min(blocks) <= 1
    with pytest.raises(InputError, match="more shards than"):
        Shard(0, -(-n // block) + 1).span(n, block, "blocks")


def test_shard_options_and_torchrun(monkeypatch):
    monkeypatch.delenv("RANK", raising=False)
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert resolve_shard(None, None) == Shard(0, 1) and resolve_shard(2, 4) == Shard(2, 4)
    assert Shard(2, 4).out_dir("o").as_posix() == "o/shard-00002-of-00004" and Shard().out_dir("o").as_posix() == "o"
    for index, count, message in [(4, 4, "out of range"), (-1, 2, "out of range"), (0, 0, "at least 1"),
                                  (None, 3, "give --shard-index")]:  # fmt: skip
        with pytest.raises(InputError, match=message):
            resolve_shard(index, count)
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("WORLD_SIZE", "5")
    assert resolve_shard(None, None) == Shard(3, 5)
    assert resolve_shard(1, 2) == Shard(1, 2)  # explicit options win over torchrun's
    monkeypatch.setenv("WORLD_SIZE", "1")
    assert resolve_shard(None, None) == Shard(0, 1)


# --------------------------------------------------------------------------- eval

EVAL = ["--split", "val", "--planners", "expert,constant-velocity", "--shift", "both", "--batch", "2",
        "--device", "cpu"]  # fmt: skip


@pytest.fixture(scope="module")
def eval_runs(procedural_store, tmp_path_factory):
    """The single run and its 3 shards (6 val scenarios, batches of 2; shard 1 launched as torchrun's rank 1)."""
    root = tmp_path_factory.mktemp("sharded-eval")
    args = ["eval", "--store", str(procedural_store), *EVAL]
    _ok([*args, "--out", str(root / "single")])
    _ok([*args, "--out", str(root / "sh"), "--shard-index", "0", "--num-shards", "3"])
    _ok([*args, "--out", str(root / "sh")], env={"RANK": "1", "WORLD_SIZE": "3", "LOCAL_RANK": "1"})
    _ok([*args, "--out", str(root / "sh"), "--shard-index", "2", "--num-shards", "3"])
    parts = [root / "sh" / Shard(i, 3).name for i in (2, 0, 1)]  # any order
    return root, parts


@pytest.mark.slow  # seconds: left out of the quick tier
def test_sharded_eval_merges_into_the_single_run(eval_runs, procedural_store):
    root, parts = eval_runs
    single, merged = root / "single", root / "merged"
    config = _json(parts[1] / "config.json")
    assert config["scenarios"] == 2 and config["shard"]["index"] == 0 and config["shard"]["count"] == 3
    assert config["shard"]["run_fingerprint"] == _json(single / "config.json")["fingerprint"]
    res = _ok(["merge", "eval", *map(str, parts), "--out", str(merged)])
    assert "merged 3 shard folders" in res.output and "| expert | delta | log | both |" in res.output
    assert _files(merged) == _files(single)
    for name in ("episodes.parquet", *(f.as_posix() for f in _files(single) if f.name == "episodes.parquet")):
        a, b = pq.read_table(single / name), pq.read_table(merged / name)
        assert a.schema.equals(b.schema, check_metadata=True) and a.equals(b), name
    exact = {Path("config.json"), Path("summary.json")}  # and every table: byte for byte
    for f in _files(single):
        if f.suffix in (".md", ".csv", ".parquet") or f in exact:
            assert (single / f).read_bytes() == (merged / f).read_bytes(), f  # byte for byte
        else:  # timing.json, runs/KEY/summary.json: all but the times
            a, b = _json(single / f), _json(merged / f)
            assert {k: v for k, v in a.items() if k not in TIMING_KEYS} == {
                k: v for k, v in b.items() if k not in TIMING_KEYS
            }, f
    # the merged folder is the single run's: `ecd eval` with the same arguments resumes it (every run done)
    before = (merged / "summary.json").read_bytes()
    _ok(["eval", "--store", str(procedural_store), *EVAL, "--out", str(merged)])
    assert (merged / "summary.json").read_bytes() == before


@pytest.mark.slow  # seconds: left out of the quick tier
def test_merge_eval_refuses_incomplete_or_mismatched_parts(eval_runs, tmp_path):
    root, parts = eval_runs
    p0, p1, p2 = sorted(parts)
    out = ["--out", str(tmp_path / "m")]
    _one_line_error(["merge", "eval", str(p0), str(p2), *out], "missing shard-00001-of-00003")
    _one_line_error(["merge", "eval", str(p0), str(p0), str(p1), str(p2), *out], "given twice")
    _one_line_error(["merge", "eval", str(p0), str(root / "single"), *out], "not one shard of several")
    bad = tmp_path / "bad1"
    shutil.copytree(p1, bad)
    config = _json(bad / "config.json")
    config["code_version"] = {**config["code_version"], "git_commit": "0" * 40}
    (bad / "config.json").write_text(json.dumps(config))
    res = _one_line_error(["merge", "eval", str(p0), str(bad), str(p2), *out], "'code_version' differs")
    assert str(bad) in res.output
    config = _json(p1 / "config.json")
    config["shard"]["count"] = 4
    (bad / "config.json").write_text(json.dumps(config))
    _one_line_error(["merge", "eval", str(p0), str(bad), str(p2), *out], "parts must come from one run")
    shutil.copy(p1 / "config.json", bad / "config.json")
    (bad / "timing.json").unlink()  # an interrupted shard
    _one_line_error(["merge", "eval", str(p0), str(bad), str(p2), *out], "unfinished")
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--shard-index", "3", "--num-shards", "3"], "out of range"),
        (["--shard-index", "-1", "--num-shards", "3"], "out of range"),
        (["--shard-index", "0", "--num-shards", "0"], "at least 1"),
        (["--num-shards", "3"], "give --shard-index"),
        (["--shard-index", "0", "--num-shards", "4"], "more shards than the 3 batches"),
    ],
)
def test_bad_shard_options_are_one_line_exit_2(procedural_store, tmp_path, args, message):
    _one_line_error(["eval", "--store", str(procedural_store), *EVAL, "--out", str(tmp_path / "x"), *args], message)
    assert not (tmp_path / "x").exists()


# --------------------------------------------------------------------------- embed


@pytest.mark.slow  # seconds: left out of the quick tier
def test_sharded_embed_merges_into_the_single_run(procedural_store, il_checkpoint, tmp_path):
    # 12 train scenarios in chunks of 3: 4 part files; 3 shards take 2, 1 and 1 of them
    args = ["embed", "--store", str(procedural_store), "--checkpoint", str(il_checkpoint), "--chunk", "3",
            "--batch", "2", "--device", "cpu"]  # fmt: skip
    single, sh, merged = tmp_path / "single", tmp_path / "sh", tmp_path / "merged"
    _ok([*args, "--out", str(single)])
    for i in range(3):
        _ok([*args, "--out", str(sh), "--shard-index", str(i), "--num-shards", "3"])
    parts = [sh / Shard(i, 3).name for i in range(3)]
    assert [_json(p / "manifest.json")["shards"] for p in parts] == [
        ["part-00000.parquet", "part-00001.parquet"], ["part-00002.parquet"], ["part-00003.parquet"],
    ]  # fmt: skip
    assert read_embeddings(parts[1]).ids == read_embeddings(single).ids[6:9]  # a shard is an embeddings folder too
    _one_line_error(["merge", "embed", str(parts[0]), str(parts[2]), "--out", str(merged)], "missing shard-00001")
    _ok(["merge", "embed", *map(str, parts[::-1]), "--out", str(merged)])
    a, b = read_embeddings(single), read_embeddings(merged)
    assert a.ids == b.ids and a.family == b.family and a.intention == b.intention and a.manifest == b.manifest
    assert a.vectors.dtype == b.vectors.dtype and np.array_equal(a.vectors.view(np.uint32), b.vectors.view(np.uint32))
    assert _files(merged) == _files(single)
    assert all((single / f).read_bytes() == (merged / f).read_bytes() for f in _files(single))  # nothing differs
    too_many = [*args, "--out", str(sh), "--shard-index", "0", "--num-shards", "5"]
    _one_line_error(too_many, "more shards than the 4 chunks")


@pytest.mark.slow
def test_sharded_reactive_sweep_merges_into_the_single_run(procedural_store, tmp_path):
    # reactive IDM agents and the sweep figure; sweep.svg differs between any two runs (matplotlib's date and ids)
    args = ["eval", "--store", str(procedural_store), "--split", "val", "--planners", "idm", "--agents", "reactive",
            "--sweep", "--sweep-xy", "0,1", "--sweep-yaw", "4", "--batch", "2", "--limit", "4", "--device",
            "cpu"]  # fmt: skip
    _ok([*args, "--out", str(tmp_path / "single")])
    for i in range(2):
        _ok([*args, "--out", str(tmp_path / "sh"), "--shard-index", str(i), "--num-shards", "2"])
    _ok(["merge", "eval", *map(str, sorted((tmp_path / "sh").iterdir())), "--out", str(tmp_path / "merged")])
    for name in ("episodes.parquet", "summary.json", "summary.md", "summary_intention.csv", "sweep.png"):
        assert (tmp_path / "single" / name).read_bytes() == (tmp_path / "merged" / name).read_bytes(), name
    assert (tmp_path / "merged" / "sweep.svg").is_file()
