"""`ecd embed` and `ecd sample --method sne`: latents equal the planner's own encoder pass, SNE-Sampling
checked against a loop reference, deterministic across processes and thread counts, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from cli import app
from model.checkpoint import load_model
from model.network import compact
from model.tokens import observe
from pipeline.sample import SneSettings, nearest_unique, principal_components, sne_sample, tsne_map
from pipeline.store.embeddings import read_embeddings
from pipeline.store.loader import ScenarioStore
from pipeline.util.scenario_ids import family_of
from sim.config import SimConfig
from sim.env import Simulator
from sim.intention import INTENTIONS

runner = CliRunner()


def _ok(args):
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return res


def _clusters(n_per: int = 120, centres: int = 5, dims: int = 16, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.normal(4.0 * c, 1.0, (n_per, dims)) for c in range(centres)]).astype(np.float32)


def test_family_of_synthetic_ids():
    assert family_of("synth-train-grid-0000-00-0") == "grid"
    assert family_of("synth-val-roundabout-0012-03-1") == "roundabout"
    assert family_of("1a2b3c4d5e") is None


@pytest.mark.slow  # seconds: left out of the quick tier
def test_nearest_unique_matches_a_greedy_loop_over_all_pairs():
    rng = np.random.default_rng(1)
    points, centres = rng.normal(size=(60, 2)), rng.normal(size=(25, 2)) * 0.3  # centres crowd: duplicates likely
    chosen, dist = nearest_unique(points, centres, candidates=len(points))
    pairs = sorted((float(np.linalg.norm(points[p] - centres[c])), c, p) for c in range(25) for p in range(60))
    ref, taken = {}, set()
    for _, c, p in pairs:
        if c not in ref and p not in taken:
            ref[c], taken = p, taken | {p}
    assert chosen.tolist() == [ref[c] for c in range(25)]
    assert np.allclose(dist, np.linalg.norm(points[chosen] - centres, axis=1))
    few, _ = nearest_unique(points, centres, candidates=2)  # the fallback path: still one point each
    assert len(set(few.tolist())) == 25


@pytest.mark.slow  # seconds: left out of the quick tier
def test_tsne_map_does_not_depend_on_the_thread_count():
    x = _clusters(n_per=60)
    one, two = (tsne_map(x, 3, SneSettings(early_exaggeration_iter=50, n_iter=50, n_jobs=j)) for j in (1, 2))
    assert np.array_equal(one, two)


def test_principal_components_match_scikit_learn_up_to_sign():
    from sklearn.decomposition import PCA

    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 12)) @ rng.normal(size=(12, 12))  # correlated, distinct variances
    ours = principal_components(x, 4)
    theirs = PCA(n_components=4, svd_solver="full").fit_transform(x)
    signs = np.sign((ours * theirs).sum(axis=0))
    assert np.allclose(ours, theirs * signs, atol=1e-8)
    assert (np.diff(np.var(ours, axis=0)) <= 0).all()  # in decreasing variance
    # the axes are signed by the covariance's eigenvectors alone: the mirrored points project to the negation
    assert np.allclose(principal_components(-x, 4), -ours, atol=1e-8)


@pytest.mark.slow  # seconds: left out of the quick tier
def test_a_pool_above_pca_above_is_mapped_from_its_principal_components_on_any_thread_count():
    x = _clusters(n_per=60)
    s = SneSettings(early_exaggeration_iter=50, n_iter=50, pca_dims=8, pca_above=100)
    one, two = (tsne_map(x, 3, replace(s, n_jobs=j)) for j in (1, 2))
    assert np.array_equal(one, two)
    assert np.array_equal(one, tsne_map(principal_components(x.astype(np.float64), 8), 3, replace(s, n_jobs=1)))
    assert not np.array_equal(one, tsne_map(x, 3, replace(s, pca_above=10**6, n_jobs=1)))  # the step did act


@pytest.mark.slow  # seconds: left out of the quick tier
def test_a_small_pool_uses_one_thread_barnes_hut_and_keeps_its_clusters_apart():
    x = _clusters(n_per=20, centres=3)  # 60 points: under bh_below
    one, two = (tsne_map(x, 3, SneSettings(n_jobs=j)) for j in (1, 2))
    assert np.array_equal(one, two)  # BH would depend on the thread count if it used more than one
    centroid = np.stack([one[i * 20 : (i + 1) * 20].mean(axis=0) for i in range(3)])
    spread = max(np.linalg.norm(one[i * 20 : (i + 1) * 20] - centroid[i], axis=1).max() for i in range(3))
    gaps = [np.linalg.norm(centroid[i] - centroid[j]) for i in range(3) for j in range(i + 1, 3)]
    assert min(gaps) > spread  # three separate islands, as the latents are


@pytest.mark.slow  # seconds: left out of the quick tier
def test_sne_picks_one_scenario_per_cluster_and_covers_every_mode():
    x = _clusters(n_per=60, centres=5)
    res = sne_sample(x, k=10, pool=300, seed=0, s=SneSettings(early_exaggeration_iter=100, n_iter=150))
    assert len(set(res.chosen.tolist())) == 10 and sorted(set(res.cluster.tolist())) == list(range(10))
    assert all(res.cluster[res.chosen[i]] == i for i in range(10))  # each chosen point lies in its own cluster
    modes = {int(res.pool[i]) // 60 for i in res.chosen}
    assert modes == set(range(5))  # random draws of 10 miss a mode with probability ~ 1 − (5!·S(10,5))/5^10 ≈ 0.48


@pytest.mark.slow
def test_sne_is_the_same_in_another_process():
    x = _clusters(n_per=80)
    code = (
        "import numpy as np, sys; from pipeline.sample import sne_sample, SneSettings; "
        "x = np.frombuffer(sys.stdin.buffer.read(), dtype=np.float32).reshape(-1, 16); "
        "r = sne_sample(x, 12, 300, 4, SneSettings(n_iter=200)); print(r.pool[r.chosen].tolist())"
    )
    # 320 points: openTSNE's FFT path, the one published pools (320, 1,600, 10,000) take.
    out = subprocess.run([sys.executable, "-c", code], input=x.tobytes(), capture_output=True, check=True).stdout
    here = sne_sample(x, 12, 300, 4, SneSettings(n_iter=200))
    assert json.loads(out) == here.pool[here.chosen].tolist()


def test_embed_is_the_planners_encoder_at_t10_and_resumes(procedural_store, il_checkpoint, tmp_path):
    out = tmp_path / "emb"
    _ok(["embed", "--store", str(procedural_store), "--checkpoint", str(il_checkpoint), "--chunk", "5", "--batch", "3",
         "--device", "cpu", "--out", str(out)])  # fmt: skip
    emb = read_embeddings(out)
    reader = ScenarioStore(procedural_store)
    assert emb.ids == reader.ids("train") and len(emb.manifest["shards"]) == 3
    model, layout, _ = load_model(il_checkpoint)
    sc = reader.load("train", reader.ids("train"))
    sim = Simulator(sc, SimConfig())  # the reference: the simulator's own reset and observation
    tok = observe(sim, sim.reset(), layout)
    with torch.no_grad():
        ref = model.encoder(*compact(tok.values, tok.mask, layout)).numpy()
    assert np.allclose(emb.vectors, ref, atol=1e-5)
    assert set(emb.intention) <= set(INTENTIONS) and len(emb.intention) == len(emb.ids)
    assert emb.manifest["dims"] == 64 and len(emb.manifest["checkpoint_sha256"]) == 64
    first = (out / "part-00000.parquet").stat().st_mtime_ns
    (out / "part-00002.parquet").unlink()  # an interrupted run: the last shard missing
    _ok(["embed", "--store", str(procedural_store), "--checkpoint", str(il_checkpoint), "--chunk", "5", "--batch", "3",
         "--device", "cpu", "--out", str(out)])  # fmt: skip
    assert (out / "part-00000.parquet").stat().st_mtime_ns == first  # finished shards kept
    assert np.array_equal(read_embeddings(out).vectors, emb.vectors)


@pytest.mark.slow
def test_sample_sne_writes_manifest_map_picture_and_spread(procedural_store, il_checkpoint, tmp_path):
    emb = tmp_path / "emb"
    _ok(["embed", "--store", str(procedural_store), "--checkpoint", str(il_checkpoint), "--device", "cpu",
         "--out", str(emb)])  # fmt: skip
    out = tmp_path / "sne.json"
    args = ["sample", "--method", "sne", "--k", "4", "--store", str(procedural_store), "--embeddings", str(emb),
            "--sne.n-iter", "100", "--seed", "2"]  # fmt: skip
    _ok([*args, "--out", str(out)])
    manifest = json.loads(out.read_text())
    ids = ScenarioStore(procedural_store).ids("train")
    assert manifest["method"] == "sne" and manifest["pool"] == 12 and len(set(manifest["ids"])) == 4
    assert manifest["ids"] == [i for i in ids if i in set(manifest["ids"])]  # store order
    assert sorted(c["cluster"] for c in manifest["chosen"]) == [0, 1, 2, 3]
    assert manifest["embeddings"]["checkpoint_sha256"] == read_embeddings(emb).manifest["checkpoint_sha256"]
    assert out.with_suffix(".png").stat().st_size > 10_000 and "SDC manoeuvre" in out.with_suffix(".md").read_text()
    table = pq.read_table(out.with_suffix(".map.parquet"))
    assert table.num_rows == 12 and sum(table.column("chosen").to_pylist()) == 4
    _ok([*args, "--out", str(tmp_path / "again.json")])
    assert json.loads((tmp_path / "again.json").read_text())["chosen"] == manifest["chosen"]
    _ok([*args, "--exclude", str(out), "--pool", "8", "--out", str(tmp_path / "held.json")])  # the other 8
    held = json.loads((tmp_path / "held.json").read_text())
    assert not set(held["ids"]) & set(manifest["ids"]) and held["pool"] == 8 and held["excluded"] == 4
    _ok(
        [
            "train",
            "il",
            "--store",
            str(procedural_store),
            "--subset",
            str(out),
            "--epochs",
            "1",
            "--device",
            "cpu",
            "--out",
            str(tmp_path / "il"),
        ]
    )  # fmt: skip  (the manifest is a subset like random's)


@pytest.mark.slow  # seconds: left out of the quick tier
def test_bad_sampling_input_is_one_line_with_exit_2(procedural_store, il_checkpoint, tmp_path):
    emb = tmp_path / "emb"
    _ok(["embed", "--store", str(procedural_store), "--checkpoint", str(il_checkpoint), "--device", "cpu",
         "--out", str(emb)])  # fmt: skip
    nan = tmp_path / "nan"
    nan.mkdir()
    manifest = json.loads((emb / "manifest.json").read_text())
    (nan / "manifest.json").write_text(json.dumps(manifest))
    for name in manifest["shards"]:
        t = pq.read_table(emb / name)
        vec = t.column("vector").combine_chunks().values.to_numpy().copy()
        vec[3] = np.nan
        t = t.set_column(1, "vector", pa.FixedSizeListArray.from_arrays(pa.array(vec), 64))
        pq.write_table(t, nan / name)
    other = tmp_path / "other"  # embeddings claiming another store
    other.mkdir()
    for f in emb.iterdir():
        (other / f.name).write_bytes(f.read_bytes())
    (other / "manifest.json").write_text(json.dumps({**manifest, "store_manifest_sha256": "0" * 64}))
    not_ck = tmp_path / "not-a-checkpoint"
    not_ck.mkdir()
    sne = ["sample", "--method", "sne", "--store", str(procedural_store), "--out", str(tmp_path / "s.json")]
    cases = [
        ([*sne, "--k", "13", "--embeddings", str(emb)], "--k must be in 1..12"),
        ([*sne, "--k", "4", "--pool", "40", "--embeddings", str(emb)], "--pool must be in 8..12"),
        ([*sne, "--k", "2", "--pool", "3", "--embeddings", str(emb)], "--pool must be in 8..12"),
        ([*sne, "--k", "4"], "needs --embeddings"),
        ([*sne, "--k", "4", "--embeddings", str(nan)], "non-finite latent"),
        ([*sne, "--k", "4", "--embeddings", str(other)], "embeddings of another store"),
        ([*sne, "--k", "4", "--embeddings", str(tmp_path / "none")], "no embeddings"),
        (["embed", "--store", str(procedural_store), "--checkpoint", str(not_ck), "--out", str(tmp_path / "e2")],
         "not a checkpoint"),
        (["sample", "--method", "tsne"], "Invalid value for '--method'"),
    ]  # fmt: skip
    for args, needle in cases:
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and needle in res.output and "Traceback" not in res.output, (args, res.output)
        assert len(res.output.strip().splitlines()) == 1, res.output
    assert not (tmp_path / "s.json").exists()


@pytest.mark.slow
def test_bench_sample_prints_rates_and_a_row_per_pool(procedural_store):
    res = _ok(["bench", "sample", "--store", str(procedural_store), "--preset", "tiny", "--pools", "100,200",
               "--k", "5", "--dims", "8", "--device", "cpu"])  # fmt: skip
    rates = [line for line in res.output.splitlines() if line.startswith(("| store loader", "| ecd embed"))]
    assert len(rates) == 2 and all(float(r.split("|")[3].replace(",", "")) > 0 for r in rates), res.output
    pools = [line.split("|") for line in res.output.splitlines() if line.startswith(("| 100 |", "| 200 |"))]
    assert len(pools) == 2 and all(float(p[3].replace(",", "")) > 0 and float(p[4].replace(",", "")) > 0 for p in pools)
    assert [p[2].strip() for p in pools] == ["none", "none"]  # 8-d latents: nothing to project
    res = _ok(["bench", "sample", "--store", str(procedural_store), "--preset", "tiny", "--pools", "100",
               "--k", "5", "--dims", "8", "--pca", "both", "--device", "cpu"])  # fmt: skip
    rows = [line.split("|")[2].strip() for line in res.output.splitlines() if line.startswith("| 100 |")]
    assert rows == ["none", "off"], res.output


def test_the_pca_label_follows_the_rule_tsne_map_applies():
    from pipeline.bench.sample_bench import pca_label

    assert pca_label(True, 100_000, 256) == "50 of 256 dims" and pca_label(False, 100_000, 256) == "off"
    assert pca_label(True, 20_000, 256) == "none" and pca_label(True, 100_000, 50) == "none"  # at or under the bounds
