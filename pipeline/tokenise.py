"""`ecd tokenise`: replay logs in the simulator and write tokenised Parquet shards for IL.

For every scenario of the split (or of a subset manifest) the log is replayed in the simulator
(delta dynamics driven by the delta expert, which reproduces the log exactly; other objects on
log replay), and at every step t = 10..89 where the SDC's log is valid at t and t + 1 one row is
written: the observation tokens of the state (model/tokens.py, the same function the simulator's
online observations use), their mask, and the expert action from the dynamics inverse applied to
the log from t to t + 1 (sim/expert.py) in the requested action space.

    OUT/plan.json              what is being written (fingerprint of store, ids, layout, dynamics)
    OUT/part-00000.parquet ... one shard per chunk of scenarios (written atomically)
    OUT/manifest.json          written last: shards, rows, layout, dynamics, code version

Re-running with the same arguments resumes (finished shards are kept); other arguments into the
same directory are refused.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from model.checkpoint import load_layout
from model.tokens import TOKEN_WIDTH, TokenLayout, observe
from pipeline.store.loader import ScenarioStore, store_hash
from pipeline.util.atomic import atomic_path, write_json_atomic
from pipeline.util.errors import InputError
from pipeline.util.outdir import claim_output_dir
from pipeline.util.progress import Progress, report
from pipeline.util.provenance import code_version, fingerprint
from sim.choices import Dynamics
from sim.config import SimConfig
from sim.env import Simulator
from sim.expert import log_actions

FORMAT = "ecd-tokens"


@dataclass(frozen=True)
class TokeniseConfig:
    store: Path
    split: str = "train"
    dynamics: Dynamics = Dynamics.BICYCLE  # action space of the expert labels
    subset: Path | None = None  # subset manifest (JSON with "ids", or one id per line)
    out: Path | None = None  # default: STORE/tokens/SPLIT-DYNAMICS[-noego][-SUBSETHASH]
    chunk: int = 32  # scenarios per shard
    ego_token: bool = True  # delta: include the ego token (SPEC omits it; docs/model.md)
    device: str = "cpu"

    def __post_init__(self) -> None:
        object.__setattr__(self, "dynamics", Dynamics.parse(self.dynamics))
        if self.dynamics is Dynamics.BICYCLE and not self.ego_token:
            raise InputError("--no-ego-token is for delta only (the bicycle model always has the ego token)")

    @property
    def target(self) -> Path:
        return self.out or default_token_dir(self.store, self.split, self.dynamics, self.subset, self.ego_token)


def default_token_dir(store: Path, split: str, dynamics: Dynamics, subset: Path | None, ego_token: bool = True) -> Path:
    tag = f"-{hashlib.sha256(str(Path(subset).resolve()).encode()).hexdigest()[:8]}" if subset else ""
    return Path(store) / "tokens" / f"{split}-{dynamics}{'' if ego_token else '-noego'}{tag}"


@dataclass(frozen=True)
class TokenShards:
    """Tokenised samples loaded in memory (M rows)."""

    tokens: torch.Tensor  # (M, N, 7) float32
    mask: torch.Tensor  # (M, N) bool
    action: torch.Tensor  # (M, d) float32
    scenario_id: list[str]
    t: torch.Tensor  # (M,) int64
    manifest: dict


def read_subset(path: Path) -> list[str]:
    """Scenario ids of a subset manifest (JSON with "ids", or one id per line)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: subset manifest not found")
    text = path.read_text()
    try:
        data = json.loads(text)
        ids = data["ids"] if isinstance(data, dict) else data
    except (ValueError, KeyError, TypeError):
        ids = [line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")]
    if not ids or not all(isinstance(i, str) for i in ids):
        raise InputError(f"{path}: subset manifest holds no scenario ids")
    return list(ids)


def split_ids(ids: list[str], subset: Path | None, split: str, store: Path) -> list[str]:
    """The split's ids, or the subset manifest's (in its order) when given; an id the split lacks is an error."""
    if subset is None:
        return ids
    wanted, known = read_subset(subset), set(ids)
    missing = [i for i in wanted if i not in known]
    if missing:
        raise InputError(f"{subset}: scenario id {missing[0]!r} is not in split {split!r} of {store}")
    return wanted


def write_shards(
    out: Path, chunks: list[list[str]], make_table, progress: Progress | None, label: str, first: int = 0
) -> list[int]:
    """OUT/part-NNNNN.parquet for every chunk of ids (make_table(ids) -> pa.Table), numbered from
    `first`, each written atomically; shards already there are kept (a resume). Returns every
    shard's row count."""
    rows = []
    for k, part_ids in enumerate(chunks):
        path = out / f"part-{first + k:05d}.parquet"
        if not path.is_file():
            table = make_table(part_ids)
            with atomic_path(path) as tmp:
                pq.write_table(table, tmp, compression="zstd", write_page_checksum=True)
        rows.append(pq.read_metadata(path).num_rows)
        report(progress, label, k + 1, len(chunks))
    return rows


def _schema(layout: TokenLayout, d: int) -> pa.Schema:
    n = layout.num_tokens
    return pa.schema([
        ("scenario_id", pa.string()), ("t", pa.int16()),
        ("tokens", pa.list_(pa.float32(), n * TOKEN_WIDTH)), ("mask", pa.list_(pa.bool_(), n)),
        ("action", pa.list_(pa.float32(), d)),
    ])  # fmt: skip


def tokenise_chunk(reader: ScenarioStore, split: str, ids: list[str], dynamics: Dynamics, layout: TokenLayout, device):
    """pa.Table of every valid (scenario, t) row of the scenarios `ids`."""
    sc = reader.load(split, ids, device=device)
    sim = Simulator(sc, SimConfig(dynamics=Dynamics.DELTA, agents="log", end_on_arrival=False))
    actions, ok = log_actions(sc.log, dynamics)  # (B, A, T-1, d), (B, A, T-1)
    b, s = sim.bidx, sim.sdc
    sdc_actions, sdc_ok = actions[b, s], ok[b, s]  # (B, T-1, d), (B, T-1)
    state = sim.reset()
    cols: dict[str, list] = {"scenario_id": [], "t": [], "tokens": [], "mask": [], "action": []}
    for t in range(sim.config.first_step, sim.config.last_step):
        tok = observe(sim, state, layout)
        rows = sdc_ok[:, t].cpu().numpy()
        cols["scenario_id"] += [sid for sid, keep in zip(sc.scenario_id, rows, strict=True) if keep]
        cols["t"].append(np.full(int(rows.sum()), t, np.int16))
        cols["tokens"].append(tok.values.cpu().numpy()[rows].reshape(int(rows.sum()), -1))
        cols["mask"].append(tok.mask.cpu().numpy()[rows])
        cols["action"].append(sdc_actions[:, t].cpu().numpy().astype(np.float32)[rows])
        state, _ = sim.step(state, sim.expert_action(state))
    schema = _schema(layout, sdc_actions.shape[-1])

    def fixed(arrays: list[np.ndarray], typ: pa.DataType) -> pa.Array:
        flat = np.concatenate(arrays).reshape(-1)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=typ.value_type), typ.list_size)

    return pa.table(
        [
            pa.array(cols["scenario_id"], pa.string()), pa.array(np.concatenate(cols["t"]), pa.int16()),
            fixed(cols["tokens"], schema.field("tokens").type), fixed(cols["mask"], schema.field("mask").type),
            fixed(cols["action"], schema.field("action").type),
        ],
        schema=schema,
    )  # fmt: skip


def run(cfg: TokeniseConfig, progress: Progress | None = None) -> dict:
    """Write the shards and manifest into cfg.target (resuming finished shards); returns the manifest."""
    store, split, subset, dynamics, out = cfg.store, cfg.split, cfg.subset, cfg.dynamics, Path(cfg.target)
    reader = ScenarioStore(store)
    if split not in reader.splits:
        raise InputError(f"{store}: no split {split!r} (the store has {', '.join(reader.splits) or 'none'})")
    ids = split_ids(reader.ids(split), subset, split, store)
    layout = TokenLayout.for_dynamics(dynamics, ego_token=cfg.ego_token)
    chunks = [ids[i : i + cfg.chunk] for i in range(0, len(ids), cfg.chunk)]
    plan = {
        "format": FORMAT, "store": str(Path(store).resolve()), "split": split,
        "store_manifest_sha256": store_hash(store), "subset": str(Path(subset).resolve()) if subset else None,
        "dynamics": str(dynamics),
        "action_names": list(dynamics.action_names),
        "layout": layout.to_dict(), "chunks": chunks,
    }  # fmt: skip
    key = fingerprint(plan)
    claim_output_dir(out, "plan.json", key, "tokens")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "plan.json", {**plan, "fingerprint": key})
    rows = write_shards(out, chunks, lambda part: tokenise_chunk(reader, split, part, dynamics, layout, cfg.device),
                        progress, f"tokenise {split} ({dynamics})")  # fmt: skip
    manifest = {
        **{k: v for k, v in plan.items() if k != "chunks"}, "fingerprint": key, "scenarios": len(ids),
        "shards": [f"part-{k:05d}.parquet" for k in range(len(chunks))], "rows": rows, "total_rows": sum(rows),
        "code_version": code_version(),
    }  # fmt: skip
    write_json_atomic(out / "manifest.json", manifest)
    return manifest


def read_manifest(path: Path) -> dict:
    man = Path(path) / "manifest.json"
    if not man.is_file():
        raise InputError(f"{path}: no tokenised shards (manifest.json missing; run `ecd tokenise`)")
    data = json.loads(man.read_text())
    if data.get("format") != FORMAT:
        raise InputError(f"{man}: not an ecd token manifest")
    try:
        data["dynamics"] = Dynamics(data.get("dynamics"))
    except ValueError:
        raise InputError(f"{man}: unknown dynamics {data.get('dynamics')!r} (an older ecd's? re-tokenise)") from None
    data["layout"] = load_layout(data.get("layout", {}), man)
    return data


def load_shards(path: Path, ids: set[str] | None = None) -> TokenShards:
    """All rows (optionally of the scenarios `ids`) into memory."""
    manifest = read_manifest(path)
    n = manifest["layout"].num_tokens
    tokens, masks, actions, sids, ts = [], [], [], [], []
    for name in manifest["shards"]:
        file = Path(path) / name
        try:
            table = pq.read_table(file, page_checksum_verification=True)
        except Exception as exc:  # any Parquet failure: a bad (truncated, foreign) file
            raise InputError(f"{file}: unreadable token shard ({exc})") from None
        if ids is not None:
            keep = np.isin(table.column("scenario_id").to_numpy(zero_copy_only=False), list(ids))
            table = table.filter(pa.array(keep))
        tokens.append(_flat(table, "tokens").reshape(-1, n, TOKEN_WIDTH))
        masks.append(_flat(table, "mask").reshape(-1, n))
        actions.append(_flat(table, "action").reshape(table.num_rows, -1))
        sids += table.column("scenario_id").to_pylist()
        ts.append(table.column("t").to_numpy())
    cat = lambda parts, dtype: torch.from_numpy(np.concatenate(parts).astype(dtype))  # noqa: E731
    return TokenShards(
        cat(tokens, np.float32), cat(masks, bool), cat(actions, np.float32), sids, cat(ts, np.int64), manifest
    )


def _flat(table: pa.Table, column: str) -> np.ndarray:
    """The values of a fixed-size-list column as one flat numpy array."""
    return table.column(column).combine_chunks().values.to_numpy(zero_copy_only=False)
