"""`ecd embed`: the encoder's scene latent of every scenario, for SNE-Sampling (SPEC §6).

For every scenario of the split (streamed from the store in chunks, never the whole split at once)
the simulator is reset at t = 10 (the log copied up to the current step, nothing shifted), the
observation tokens are built exactly as the planner sees them (model/tokens.py `observe`), and the
checkpoint's scene encoder maps them to its latent: the query (CLS) output, `hidden` wide (128 for
`tiny`, 256 for `paper`).

    EMB/plan.json              what is being written (fingerprint of store, ids, checkpoint)
    EMB/part-00000.parquet ... one shard per chunk: scenario_id, vector (float32 × hidden),
                               family (synthetic ids: the network family, else null) and
                               intention (the SDC's manoeuvre class, sim/intention.py)
    EMB/manifest.json          written last: shards, rows, dims, the checkpoint's sha256, the
                               store's manifest sha256, the code version

With --num-shards N, shard I embeds one contiguous block of whole chunks into
EMB/shard-IIIII-of-NNNNN/, its part files numbered as in the single run (pipeline/store/sharding.py;
plan.json and manifest.json record the shard); `ecd merge embed` joins the N parts (pipeline/merge.py).

Re-running with the same arguments resumes (finished shards are kept; each is written atomically);
other arguments into the same directory are refused. A non-finite latent stops the stage with the
scenario named.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from model.checkpoint import load_model, read_config
from model.network import compact
from model.tokens import TokenLayout, observe
from pipeline.store.embed_config import EmbedConfig
from pipeline.store.embeddings import FORMAT, embedding_schema, shard_dims
from pipeline.store.loader import ScenarioStore, store_hash
from pipeline.store.shard_writer import write_shards
from pipeline.store.subset import subset_ids
from pipeline.util.atomic import write_json_atomic
from pipeline.util.input_error import InputError
from pipeline.util.outdir import claim_output_dir
from pipeline.util.progress import Progress
from pipeline.util.provenance import code_version, fingerprint
from pipeline.util.scenario_ids import family_of
from sim.config import SimConfig
from sim.idm import Paths, build_paths
from sim.intention import INTENTIONS, sdc_intention
from sim.route_progress import Route, build_route, project
from sim.scenario import CURRENT_STEP


def checkpoint_sha256(path: Path) -> str:
    """sha256 of the checkpoint's weights file (model.pt)."""
    h = hashlib.sha256()
    with (Path(path) / "model.pt").open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class _LogState:
    """What `observe` reads of a simulator and its state, taken straight from the log at t = 10:
    the state Simulator.reset() starts from when nothing is shifted (tested equal), without the
    simulator's road-edge and route set-up, which the observation does not use."""

    scenario: object
    bidx: torch.Tensor  # (B,)
    sdc: torch.Tensor  # (B,)
    sdc_onehot: torch.Tensor  # (B, A)
    length: torch.Tensor  # (B, A)
    width: torch.Tensor
    xyz: torch.Tensor  # (B, A, 3) at t = 10
    yaw: torch.Tensor  # (B, A)
    vel: torch.Tensor  # (B, A, 2)
    valid: torch.Tensor  # (B, A)

    @classmethod
    def at_current_step(cls, sc) -> _LogState:
        log, t = sc.log, CURRENT_STEP
        b = torch.arange(sc.batch_size, device=log.valid.device)
        sdc = sc.objects.sdc_index
        onehot = torch.zeros_like(log.valid[:, :, t])
        onehot[b, sdc] = True
        return cls(sc, b, sdc, onehot, log.dims[..., 0], log.dims[..., 1], log.xyz[:, :, t], log.yaw[:, :, t],
                   log.vel[:, :, t], log.valid[:, :, t])  # fmt: skip

    @property
    def sdc_paths(self) -> Paths:
        """The SDC's logged path (the `path` layout's samples read it), as Simulator.sdc_paths."""
        log, b, s = self.scenario.log, self.bidx, self.sdc
        return build_paths(log.xyz[b, s, :, :2][:, None], log.yaw[b, s][:, None], log.valid[b, s][:, None])

    @cached_property
    def route(self) -> Route:
        """The SDC's logged route, as Simulator.route (made once: route_s and the clock read it)."""
        log, b, s = self.scenario.log, self.bidx, self.sdc
        return build_route(log.xyz[b, s, :, :2], log.valid[b, s])

    @property
    def route_s(self) -> torch.Tensor:
        """(B,) the SDC's arc length on its route at t = 10, as Simulator.reset() projects it."""
        route = self.route
        return project(route, self.xyz[self.bidx, self.sdc, :2], route.time_arc[:, CURRENT_STEP])

    @property
    def t(self) -> torch.Tensor:
        """(B,) the step, t = 10 (the clock layout reads it)."""
        return torch.full_like(self.bidx, CURRENT_STEP)

    @property
    def config(self) -> SimConfig:
        """The simulator's default config: the clock layout reads its last step."""
        return SimConfig()


@torch.no_grad()
def embed_batch(model, layout: TokenLayout, sc) -> tuple[torch.Tensor, torch.Tensor]:
    """(latents (B, hidden) float32, intention codes (B,)) of a batch of scenarios at t = 10."""
    view = _LogState.at_current_step(sc)
    tok = observe(view, view, layout)
    values, mask = compact(tok.values, tok.mask, layout)
    return model.encoder(values, mask).to(torch.float32), sdc_intention(sc)


def embed_chunk(reader: ScenarioStore, split: str, ids: list[str], model, layout, batch: int, device) -> pa.Table:
    vectors, intentions = [], []
    for sc in reader.batches(split, batch, device=device, ids=ids):
        z, code = embed_batch(model, layout, sc)
        bad = ~torch.isfinite(z).all(dim=1)
        if bool(bad.any()):
            sid = sc.scenario_id[int(bad.nonzero()[0])]
            raise InputError(f"{reader.root}: scenario {sid!r} of split {split!r}: non-finite encoder latent")
        vectors.append(z.cpu().numpy())
        intentions += [INTENTIONS[int(c)] for c in code.cpu()]
    flat = np.concatenate(vectors)
    dims = flat.shape[1]
    return pa.table(
        [
            pa.array(ids, pa.string()),
            pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1), pa.float32()), dims),
            pa.array([family_of(i) for i in ids], pa.string()), pa.array(intentions, pa.string()),
        ],
        schema=embedding_schema(dims),
    )  # fmt: skip


def run(cfg: EmbedConfig, progress: Progress | None = None) -> dict:
    """Write the embedding shards and manifest into cfg.out (resuming finished shards); the manifest."""
    store, split, out = Path(cfg.store), cfg.split, cfg.out_dir
    reader = ScenarioStore(store)
    if split not in reader.splits:
        raise InputError(f"{store}: no split {split!r} (the store has {', '.join(reader.splits) or 'none'})")
    ids = subset_ids(reader.ids(split), cfg.subset, split, store)
    if not ids:
        raise InputError(f"{store}: split {split!r} has no scenarios to embed")
    config = read_config(cfg.checkpoint)
    model, layout, _ = load_model(cfg.checkpoint, cfg.device)
    chunks = [ids[i : i + cfg.chunk] for i in range(0, len(ids), cfg.chunk)]
    plan = {
        "format": FORMAT, "store": str(store.resolve()), "split": split, "store_manifest_sha256": store_hash(store),
        "subset": str(Path(cfg.subset).resolve()) if cfg.subset else None,
        "checkpoint": str(Path(cfg.checkpoint).resolve()), "checkpoint_sha256": checkpoint_sha256(cfg.checkpoint),
        "preset": config["preset"], "dynamics": config["dynamics"], "latent": "encoder query (CLS) output at t = 10",
        "chunks": chunks,
    }  # fmt: skip
    key = fingerprint(plan)
    mine, span = range(len(chunks)), range(len(ids))  # the chunks and ids this process embeds
    if not cfg.shard.whole:  # whole chunks, named as in the single run: merging copies the files
        mine = cfg.shard.blocks(len(chunks), f"chunks of --chunk {cfg.chunk} over {len(ids)} scenarios")
        span = range(mine.start * cfg.chunk, min(mine.stop * cfg.chunk, len(ids)))
        plan["shard"] = cfg.shard.record(span, len(ids), key, batch=cfg.batch, device=cfg.device)
        key = fingerprint(plan)
    claim_output_dir(
        out, "plan.json", key, "embeddings", complete="manifest.json", finish=lambda old: _embed_command(old, out)
    )
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "plan.json", {**plan, "fingerprint": key})
    embed_part = lambda part: embed_chunk(reader, split, part, model, layout, cfg.batch, cfg.device)  # noqa: E731
    rows = write_shards(out, chunks[mine.start : mine.stop], embed_part, progress, f"embed {split}", mine.start)
    names = [f"part-{k:05d}.parquet" for k in mine]
    manifest = {
        **{k: v for k, v in plan.items() if k != "chunks"}, "fingerprint": key, "scenarios": len(span),
        "dims": shard_dims(out / names[0]), "shards": names, "rows": rows, "code_version": code_version(),
    }  # fmt: skip
    write_json_atomic(out / "manifest.json", manifest)
    return manifest


def _embed_command(plan: dict, out: Path) -> str:
    """The `ecd embed` command that resumes the folder `out` (its plan.json holds the options)."""
    if plan.get("shard"):  # out is the shard's folder OUT/shard-IIIII-of-NNNNN
        shard = f"--shard-index {plan['shard'].get('index')} --num-shards {plan['shard'].get('count')} "
        return f"ecd embed --config {out / 'plan.json'} {shard}--out {out.parent}"
    return f"ecd embed --config {out / 'plan.json'} --out {out}"


def report_line(cfg: EmbedConfig, manifest: dict) -> str:
    return (f"wrote {cfg.out_dir}: {manifest['scenarios']} latents of {manifest['dims']} dims (split {cfg.split!r}, "
            f"{len(manifest['shards'])} shards)")  # fmt: skip
