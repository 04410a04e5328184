"""`ecd tokenise`: offline shards equal online observations; labels; resume; bad input."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from cli import app
from model.tokens import observe
from pipeline.store.loader import ScenarioStore
from pipeline.tokens.shards import load_shards
from sim.config import SimConfig
from sim.env import Simulator
from sim.expert import log_actions

runner = CliRunner()


@pytest.fixture(scope="module", params=["bicycle", "delta"])
def shards(request, synth_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("tok") / request.param
    res = runner.invoke(app, ["tokenise", "--store", str(synth_store), "--split", "train", "--dynamics", request.param,
                              "--out", str(out), "--chunk", "2"])  # fmt: skip
    assert res.exit_code == 0, res.output
    return request.param, out


def test_offline_shards_equal_online_observations(synth_store, shards):
    dynamics, out = shards
    data = load_shards(out)
    layout = data.manifest["layout"]
    assert layout.ego and data.tokens.shape[1:] == (layout.num_tokens, 7)  # ego token for both by default
    store = ScenarioStore(synth_store)
    ids = store.ids("train")
    # Replay one scenario at a time (a different batch than the shards were made with).
    for sid in ids[:3]:
        sc = store.load("train", [sid])
        sim = Simulator(sc, SimConfig(dynamics="delta", end_on_arrival=False))
        state = sim.reset()
        rows = {int(t): i for i, (s, t) in enumerate(zip(data.scenario_id, data.t.tolist(), strict=True)) if s == sid}
        assert len(rows) == 80
        actions, _ = log_actions(sc.log, "bicycle" if dynamics == "bicycle" else "delta")
        for t in range(10, 90):
            tok = observe(sim, state, layout)
            i = rows[t]
            assert torch.equal(data.tokens[i], tok.values[0]) and torch.equal(data.mask[i], tok.mask[0])
            assert torch.equal(data.action[i], actions[0, int(sim.sdc[0]), t])
            state, _ = sim.step(state, sim.expert_action(state))
    assert data.action.shape[1] == (2 if dynamics == "bicycle" else 3)


def test_waypoint_tokens_without_the_ego_token(synth_store, shards, tmp_path):
    """--no-ego-token gives the SPEC's waypoint layout: the same tokens less the ego slot."""
    dynamics, out = shards
    if dynamics != "delta":
        pytest.skip("the ego token is optional for delta only")
    sid = ScenarioStore(synth_store).ids("train")[0]
    subset = tmp_path / "one.json"
    subset.write_text(json.dumps({"ids": [sid]}))
    bare = tmp_path / "bare"
    res = runner.invoke(app, ["tokenise", "--store", str(synth_store), "--dynamics", "delta", "--subset",
                              str(subset), "--no-ego-token", "--out", str(bare)])  # fmt: skip
    assert res.exit_code == 0, res.output
    without, with_ego = load_shards(bare), load_shards(out)
    layout = without.manifest["layout"]
    assert not layout.ego and without.tokens.shape[1:] == (layout.num_tokens, 7) == (188, 7)
    rows = [i for i, s in enumerate(with_ego.scenario_id) if s == sid]
    assert torch.equal(without.tokens, with_ego.tokens[rows, 1:]) and torch.equal(without.mask, with_ego.mask[rows, 1:])
    assert torch.equal(without.action, with_ego.action[rows])


def test_resume_and_refusals(synth_store, shards, tmp_path):
    dynamics, out = shards
    before = {p.name: p.read_bytes() for p in out.glob("part-*.parquet")}
    (out / "part-00001.parquet").unlink()
    (out / "manifest.json").unlink()
    args = [
        "tokenise",
        "--store",
        str(synth_store),
        "--split",
        "train",
        "--dynamics",
        dynamics,
        "--out",
        str(out),
        "--chunk",
        "2",
    ]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert {p.name: p.read_bytes() for p in out.glob("part-*.parquet")} == before
    assert json.loads((out / "manifest.json").read_text())["total_rows"] == 5 * 80
    res = runner.invoke(app, [*args[:-2], "--chunk", "3"])
    assert res.exit_code == 2 and "different arguments" in res.output


def test_subset_and_bad_input(synth_store, tmp_path):
    ids = ScenarioStore(synth_store).ids("train")
    subset = tmp_path / "subset.json"
    subset.write_text(json.dumps({"ids": ids[:2]}))
    out = tmp_path / "t"
    res = runner.invoke(app, ["tokenise", "--store", str(synth_store), "--subset", str(subset), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert set(load_shards(out).scenario_id) == set(ids[:2])
    subset.write_text(json.dumps({"ids": [ids[0], "no-such-scenario"]}))
    for args, msg in (
        (["--subset", str(subset)], "no-such-scenario"),
        (["--subset", str(tmp_path / "missing.json")], "not found"),
        (["--dynamics", "rocket"], "Invalid value for '--dynamics'"),
        (["--split", "test"], "no split"),
    ):
        res = runner.invoke(app, ["tokenise", "--store", str(synth_store), "--out", str(tmp_path / "x"), *args])
        assert res.exit_code == 2 and msg in res.output and "Traceback" not in res.output, res.output
    shard = out / "part-00000.parquet"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte in the tokens' pages: a checksum error, not other data
    shard.write_bytes(bytes(data))
    with pytest.raises(Exception, match="unreadable token shard"):
        load_shards(out)
    shard.write_bytes(b"PAR1 truncated")
    with pytest.raises(Exception, match="unreadable token shard"):
        load_shards(out)
