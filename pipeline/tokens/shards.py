"""IL's token shards: replay a store split's logs and write every valid scenario-step as a row of
Parquet shards (tokens, mask, expert action), and read them back.

    OUT/plan.json              what is being written (fingerprint of store, ids, layout, dynamics)
    OUT/part-00000.parquet ... one shard per chunk of scenarios (written atomically)
    OUT/manifest.json          written last: shards, rows, layout, dynamics, code version

`write_tokens` resumes (finished shards are kept) and refuses other arguments into the same
directory; `load_shards` reads every row into memory, pipeline/tokens/stream.py streams them.

Corrective replays (`Replays`, `ecd tokenise --replays.count N`): besides the log, every scenario is
driven N more times by the corrective tracker (sim/tracker.py) with AR(1) noise added to its
bicycle action, n_t = rho·n_(t-1) + sqrt(1 − rho²)·sigma·N(0, 1), so that the SDC wanders off
its log as a planner's own errors would take it (DART, Laskey et al. 2017). Each state of a
replay is a row labelled with the tracker's noise-free action in the requested action space (the
action that takes the SDC back to its logged path), kept while the SDC is within `max_error` of
its path. Such rows carry the replay's number in a `replay` column (the log's rows: 0); shards
without replays have no such column and are byte for byte those of before.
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
from model.planner import LearnedPlanner
from model.tokens import LAYOUTS, TOKEN_WIDTH, TokenLayout, observe
from pipeline.store.loader import ScenarioStore, store_hash
from pipeline.store.shard_writer import write_shards
from pipeline.store.subset import subset_ids
from pipeline.tokens.tokenise_config import TOKEN_CHUNK
from pipeline.util.atomic import write_json_atomic
from pipeline.util.input_error import InputError
from pipeline.util.outdir import claim_output_dir
from pipeline.util.progress import Progress
from pipeline.util.provenance import code_version, fingerprint
from pipeline.util.replays import NO_REPLAYS, Replays
from sim.choices import Dynamics
from sim.config import SimConfig
from sim.env import Simulator
from sim.expert import log_actions
from sim.tracker import TrackerGains, tracker_target

FORMAT = "ecd-tokens"


def default_token_dir(
    store: Path, split: str, dynamics: Dynamics, subset: Path | None, ego_token: bool = True,
    replays: Replays | None = None, layout: str = "paper",
) -> Path:  # fmt: skip
    tag = f"-{hashlib.sha256(str(Path(subset).resolve()).encode()).hexdigest()[:8]}" if subset else ""
    tag += "" if layout == "paper" else f"-{layout}"
    if replays is not None and replays.total:
        tag += f"-replays{replays.total}-{fingerprint(replays.to_dict())[:8]}"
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


def _schema(layout: TokenLayout, d: int, replays: bool = False) -> pa.Schema:
    n = layout.num_tokens
    return pa.schema([
        ("scenario_id", pa.string()), ("t", pa.int16()),
        ("tokens", pa.list_(pa.float32(), n * TOKEN_WIDTH)), ("mask", pa.list_(pa.bool_(), n)),
        ("action", pa.list_(pa.float32(), d)), *([("replay", pa.int8())] if replays else []),
    ])  # fmt: skip


def _keep_rows(cols: dict[str, list], ids, rows: np.ndarray, t: int, tok, action: torch.Tensor, replay: int) -> None:
    """Append the rows (B,) bool of one step: tokens, mask and action labels."""
    cols["scenario_id"] += [sid for sid, keep in zip(ids, rows, strict=True) if keep]
    cols["t"].append(np.full(int(rows.sum()), t, np.int16))
    cols["tokens"].append(tok.values.cpu().numpy()[rows].reshape(int(rows.sum()), -1))
    cols["mask"].append(tok.mask.cpu().numpy()[rows])
    cols["action"].append(action.cpu().numpy().astype(np.float32)[rows])
    cols["replay"].append(np.full(int(rows.sum()), replay, np.int8))


def _corrective_replay(
    sim: Simulator, dynamics: Dynamics, layout: TokenLayout, replays: Replays, k: int, sdc_ok, cols, driver=None
) -> None:
    """Replay k (1-based) of the chunk in `sim` (bicycle, log agents): the tracker (or the `driver`
    planner, bicycle) plus AR(1) noise drives the SDC, each state labelled with the tracker's own
    action in `dynamics`."""
    sc = sim.scenario
    key = int(hashlib.sha256(f"{replays.seed}/{k}/{sc.scenario_id[0]}".encode()).hexdigest()[:15], 16)
    gen = torch.Generator().manual_seed(key)
    sigma = torch.tensor([replays.sigma_accel, replays.sigma_curvature])
    noise = torch.zeros(sim.batch, 2)
    gains = TrackerGains(stop_decel=replays.stop_decel, stop_ahead=replays.stop_ahead)
    lead = torch.randint(0, replays.lead_max + 1, (sim.batch,), generator=gen) if replays.lead_max else None
    state = sim.reset()
    for t in range(sim.config.first_step, sim.config.last_step):
        aim = tracker_target(sim, state, gains, lead)
        label = aim.action(dynamics)
        near = aim.lateral_error.abs() <= replays.max_error
        _keep_rows(cols, sc.scenario_id, (sdc_ok[:, t] & near).cpu().numpy(), t, observe(sim, state, layout), label, k)
        draw = torch.randn(sim.batch, 2, generator=gen) * sigma
        noise = replays.rho * noise + (1.0 - replays.rho**2) ** 0.5 * draw
        if driver is not None:  # DAgger: the planner's own states
            drive = driver.act(sim, state)
        else:
            drive = label if dynamics is Dynamics.BICYCLE else aim.action(Dynamics.BICYCLE)
        state, _ = sim.step(state, drive + noise.to(drive))


def _replays_record(replays: Replays) -> dict:
    """The replays as plan.json records them: with the driver checkpoint's weights hash, so that
    other weights at the same path are another plan."""
    out = replays.to_dict()
    if replays.driver:
        weights = Path(replays.driver) / "model.pt"
        if not weights.is_file():
            raise InputError(f"{replays.driver}: no checkpoint (model.pt) to drive the replays")
        out["driver"] = str(Path(replays.driver).resolve())
        out["driver_sha256"] = hashlib.sha256(weights.read_bytes()).hexdigest()
    return out


def _load_driver(replays: Replays, device):
    """The replays' driver (a bicycle LearnedPlanner), or None."""
    if not replays.driven:
        return None
    driver = LearnedPlanner.load(Path(replays.driver), device=device)
    if driver.dynamics is not Dynamics.BICYCLE:
        raise InputError(f"{replays.driver}: the replays' driver must act in bicycle dynamics, not {driver.dynamics}")
    return driver


def tokenise_chunk(
    reader: ScenarioStore, split: str, ids: list[str], dynamics: Dynamics, layout: TokenLayout, device,
    replays: Replays = NO_REPLAYS, driver=None,
):  # fmt: skip
    """pa.Table of every valid (scenario, t) row of the scenarios `ids` (and of their corrective
    replays: 1..count the tracker's, then `driven` more driven by `driver`, a LearnedPlanner)."""
    sc = reader.load(split, ids, device=device)
    sim = Simulator(sc, SimConfig(dynamics=Dynamics.DELTA, agents="log", end_on_arrival=False))
    actions, ok = log_actions(sc.log, dynamics)  # (B, A, T-1, d), (B, A, T-1)
    b, s = sim.bidx, sim.sdc
    sdc_actions, sdc_ok = actions[b, s], ok[b, s]  # (B, T-1, d), (B, T-1)
    state = sim.reset()
    cols: dict[str, list] = {"scenario_id": [], "t": [], "tokens": [], "mask": [], "action": [], "replay": []}
    for t in range(sim.config.first_step, sim.config.last_step):
        rows = sdc_ok[:, t].cpu().numpy()
        _keep_rows(cols, sc.scenario_id, rows, t, observe(sim, state, layout), sdc_actions[:, t], 0)
        state, _ = sim.step(state, sim.expert_action(state))
    if replays.total:  # one simulator for every replay of the chunk (it holds no episode state)
        replay_sim = Simulator(sc, SimConfig(dynamics=Dynamics.BICYCLE, agents="log", end_on_arrival=False))
    for k in range(1, replays.total + 1):
        _corrective_replay(
            replay_sim, dynamics, layout, replays, k, sdc_ok, cols, driver if k > replays.count else None
        )
    schema = _schema(layout, sdc_actions.shape[-1], replays.total > 0)

    def fixed(arrays: list[np.ndarray], typ: pa.DataType) -> pa.Array:
        flat = np.concatenate(arrays).reshape(-1)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=typ.value_type), typ.list_size)

    replay = [pa.array(np.concatenate(cols["replay"]), pa.int8())] if replays.total else []
    return pa.table(
        [
            pa.array(cols["scenario_id"], pa.string()), pa.array(np.concatenate(cols["t"]), pa.int16()),
            fixed(cols["tokens"], schema.field("tokens").type), fixed(cols["mask"], schema.field("mask").type),
            fixed(cols["action"], schema.field("action").type), *replay,
        ],
        schema=schema,
    )  # fmt: skip


def write_tokens(
    store: Path,
    split: str,
    dynamics: Dynamics,
    subset: Path | None,
    out: Path,
    chunk: int = TOKEN_CHUNK,
    ego_token: bool = True,
    device: str = "cpu",
    progress: Progress | None = None,
    replays: Replays = NO_REPLAYS,
    layout_name: str = "paper",
) -> dict:
    """Write the shards and manifest of `split` (or of the subset manifest's scenarios, in its order)
    into `out`, resuming finished shards; returns the manifest."""
    out, dynamics = Path(out), Dynamics.parse(dynamics)
    reader = ScenarioStore(store)
    if split not in reader.splits:
        raise InputError(f"{store}: no split {split!r} (the store has {', '.join(reader.splits) or 'none'})")
    ids = subset_ids(reader.ids(split), subset, split, store)
    if layout_name not in LAYOUTS:
        raise InputError(f"unknown token layout {layout_name!r}; expected one of {', '.join(LAYOUTS)}")
    layout = TokenLayout.for_dynamics(dynamics, ego_token=ego_token, layout=layout_name)
    chunks = [ids[i : i + chunk] for i in range(0, len(ids), chunk)]
    plan = {
        "format": FORMAT, "store": str(Path(store).resolve()), "split": split,
        "store_manifest_sha256": store_hash(store), "subset": str(Path(subset).resolve()) if subset else None,
        "dynamics": str(dynamics),
        "action_names": list(dynamics.action_names),
        "layout": layout.to_dict(), "chunks": chunks,
        **({"replays": _replays_record(replays)} if replays.total else {}),  # absent: the plans of before kept
    }  # fmt: skip
    key = fingerprint(plan)
    driver = _load_driver(replays, device)  # a driver that cannot drive is refused before the folder is claimed
    claim_output_dir(
        out, "plan.json", key, "tokens", complete="manifest.json", finish=lambda _old: _tokenise_command(out)
    )
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "plan.json", {**plan, "fingerprint": key})

    def chunk_table(part: list[str]) -> pa.Table:
        return tokenise_chunk(reader, split, part, dynamics, layout, device, replays, driver)

    rows = write_shards(out, chunks, chunk_table, progress, f"tokenise {split} ({dynamics})")
    manifest = {
        **{k: v for k, v in plan.items() if k != "chunks"}, "fingerprint": key, "scenarios": len(ids),
        "shards": [f"part-{k:05d}.parquet" for k in range(len(chunks))], "rows": rows, "total_rows": sum(rows),
        "code_version": code_version(),
    }  # fmt: skip
    write_json_atomic(out / "manifest.json", manifest)
    return manifest


def _tokenise_command(out: Path) -> str:
    """The `ecd tokenise` command that resumes the folder `out` (its plan.json holds the options)."""
    return f"ecd tokenise --config {out / 'plan.json'} --out {out}"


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
    n, d = manifest["layout"].num_tokens, manifest["dynamics"].action_dim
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
        actions.append(_flat(table, "action").reshape(table.num_rows, d))  # (0, d) when no row is kept
        sids += table.column("scenario_id").to_pylist()
        ts.append(table.column("t").to_numpy())
    cat = lambda parts, dtype: torch.from_numpy(np.concatenate(parts).astype(dtype))  # noqa: E731
    return TokenShards(
        cat(tokens, np.float32), cat(masks, bool), cat(actions, np.float32), sids, cat(ts, np.int64), manifest
    )


def _flat(table: pa.Table, column: str) -> np.ndarray:
    """The values of a fixed-size-list column as one flat numpy array."""
    return table.column(column).combine_chunks().values.to_numpy(zero_copy_only=False)
