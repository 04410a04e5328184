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
same directory are refused. The format and its reader: pipeline/tokens/shards.py.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.tokens.shards import default_token_dir, write_tokens
from pipeline.tokens.tokenise_config import TokeniseConfig
from pipeline.util.progress import Progress


def target(cfg: TokeniseConfig) -> Path:
    """Where the shards go: --out, or the default folder of the store's tokens for these options."""
    return cfg.out or default_token_dir(cfg.store, cfg.split, cfg.dynamics, cfg.subset, cfg.ego_token, cfg.replays,
                                        cfg.layout)  # fmt: skip


def run(cfg: TokeniseConfig, progress: Progress | None = None) -> dict:
    """Write the shards and manifest into target(cfg) (resuming finished shards); returns the manifest."""
    return write_tokens(cfg.store, cfg.split, cfg.dynamics, cfg.subset, target(cfg), cfg.chunk, cfg.ego_token,
                        cfg.device, progress, cfg.replays, cfg.layout)  # fmt: skip
