"""Streaming IL samples: disjoint shards per rank, every sample at most once per epoch, bounded
memory, deterministic replay for resume, and stream training that resumes exactly."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli import app
from pipeline.tokens.shards import load_shards, read_manifest
from pipeline.tokens.stream import READ_ROWS, StreamPlan, TokenStream

runner = CliRunner()
TINY = ["--preset", "tiny", "--batch-size", "64", "--lr", "1e-3", "--device", "cpu", "--val-limit", "2"]


@pytest.fixture(scope="module")
def small_shards(synth_store, tmp_path_factory):
    """The 5 training scenarios tokenised one scenario per shard."""
    out = tmp_path_factory.mktemp("tok") / "bicycle"
    res = runner.invoke(app, ["tokenise", "--store", str(synth_store), "--out", str(out), "--chunk", "1"])
    assert res.exit_code == 0, res.output
    return out


def _plan(directory, world=1, batch=32, seed=0) -> StreamPlan:
    m = read_manifest(directory)
    return StreamPlan(tuple(m["shards"]), tuple(m["rows"]), world, batch, seed)


def test_ranks_read_disjoint_shards_and_take_the_same_steps():
    plan = StreamPlan(tuple(f"s{i}" for i in range(7)), (10, 20, 30, 40, 50, 60, 70), 3, 8, seed=1)
    for epoch in range(4):
        parts = plan.assignment(epoch)
        assert sorted(i for p in parts for i in p) == list(range(7))  # every shard once, no shard twice
        rows = [sum(plan.rows[i] for i in p) for p in parts]
        assert plan.steps(epoch) == min(rows) // 8
    assert plan.assignment(0) != plan.assignment(1)  # another shard order each epoch
    assert plan.assignment(2) == StreamPlan(plan.shards, plan.rows, 3, 8, seed=1).assignment(2)
    assert plan.total_steps(4) == sum(plan.steps(e) for e in range(4))


def _row_keys(tokens: torch.Tensor, action: torch.Tensor) -> list[bytes]:
    return [t.numpy().tobytes() + a.numpy().tobytes() for t, a in zip(tokens, action, strict=True)]


def test_a_stream_yields_each_sample_of_its_shards_at_most_once(small_shards):
    data = load_shards(small_shards)
    manifest = read_manifest(small_shards)
    n = manifest["layout"].num_tokens
    all_keys = _row_keys(data.tokens, data.action)
    owner = np.repeat(np.arange(len(manifest["shards"])), manifest["rows"])  # shard of every in-memory row
    plan = _plan(small_shards, world=2, batch=16)
    seen_by_rank = []
    for rank in range(2):
        stream = TokenStream(small_shards, plan, n, rank, epoch=0, buffer=64)
        keys = Counter(k for tok, mask, act in stream.batches() for k in _row_keys(tok, act))
        assert sum(keys.values()) == plan.steps(0) * 16
        mine = set(plan.assignment(0)[rank])
        allowed = Counter(k for k, o in zip(all_keys, owner, strict=True) if o in mine)
        # Only this rank's shards, no sample more often than it is stored (a few samples are equal).
        assert not keys - allowed
        assert stream.peak_rows <= 64 + READ_ROWS  # memory: the buffer and one record batch
        seen_by_rank.append(keys)
    assert not (seen_by_rank[0] & seen_by_rank[1]) - (Counter(all_keys) - Counter(set(all_keys)))


def test_batches_mix_shards_and_replay_exactly(small_shards):
    manifest = read_manifest(small_shards)
    n = manifest["layout"].num_tokens
    plan = _plan(small_shards, batch=32)
    first = list(TokenStream(small_shards, plan, n, 0, 0, buffer=manifest["total_rows"]).batches())
    again = list(TokenStream(small_shards, plan, n, 0, 0, buffer=manifest["total_rows"]).batches(skip=3))
    assert len(again) == len(first) - 3
    assert all(torch.equal(a[0], b[0]) and torch.equal(a[2], b[2]) for a, b in zip(first[3:], again, strict=True))
    data = load_shards(small_shards)
    owner = dict(zip(_row_keys(data.tokens, data.action), data.scenario_id, strict=True))
    scenarios = {owner[k] for k in _row_keys(first[0][0], first[0][2])}
    assert len(scenarios) >= 3  # a buffer over all shards draws from several scenarios per batch
    other = list(TokenStream(small_shards, plan, n, 0, 1, buffer=manifest["total_rows"]).batches())
    assert not torch.equal(other[0][2], first[0][2])  # another epoch, another order


def test_stream_training_resumes_exactly_and_records_its_mode(synth_store, small_shards, tmp_path):
    base = ["train", "--store", str(synth_store), "--tokens", str(small_shards), *TINY, "--epochs", "1",
            "--data", "stream", "--shuffle-buffer", "128", "--val-every", "0"]  # fmt: skip
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    res = runner.invoke(app, [*base, "--out", str(whole)])
    assert res.exit_code == 0, res.output
    steps = json.loads((whole / "summary.json").read_text())["steps"]
    plan = _plan(small_shards, batch=64)
    assert steps == plan.total_steps(1) > 2
    assert runner.invoke(app, [*base, "--out", str(parts), "--stop-after-steps", "2"]).exit_code == 0
    res = runner.invoke(app, [*base, "--out", str(parts), "--resume"])
    assert res.exit_code == 0, res.output
    a = torch.load(whole / "checkpoint" / "model.pt", weights_only=True)
    b = torch.load(parts / "checkpoint" / "model.pt", weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)
    config = json.loads((whole / "config.json").read_text())["config"]
    assert config["data"] == "stream" and config["shuffle_buffer"] == 128
    res = runner.invoke(app, [*base[:-4], "--shuffle-buffer", "10", "--out", str(tmp_path / "bad")])
    assert res.exit_code == 2 and "at least one batch" in res.output
