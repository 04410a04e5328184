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

from dataclasses import dataclass, field
from pathlib import Path

from pipeline.tokens.shards import TOKEN_CHUNK, default_token_dir, write_tokens
from pipeline.util.input_error import InputError
from pipeline.util.progress import Progress
from pipeline.util.replays import Replays
from sim.choices import Dynamics


@dataclass(frozen=True)
class TokeniseConfig:
    store: Path
    split: str = "train"
    dynamics: Dynamics = Dynamics.BICYCLE  # action space of the expert labels
    subset: Path | None = None  # subset manifest (JSON with "ids", or one id per line)
    out: Path | None = None  # default: STORE/tokens/SPLIT-DYNAMICS[-noego][-SUBSETHASH]
    chunk: int = TOKEN_CHUNK  # scenarios per shard
    ego_token: bool = True  # delta: include the ego token (SPEC omits it; docs/model.md)
    device: str = "cpu"
    replays: Replays = field(default_factory=Replays)  # corrective replays per scenario (pipeline/tokens/shards.py)
    layout: str = "paper"  # the token layout by name (model/tokens.py LAYOUTS)

    def __post_init__(self) -> None:
        object.__setattr__(self, "dynamics", Dynamics.parse(self.dynamics))
        if self.dynamics is Dynamics.BICYCLE and not self.ego_token:
            raise InputError("--no-ego-token is for delta only (the bicycle model always has the ego token)")

    @property
    def target(self) -> Path:
        return self.out or default_token_dir(self.store, self.split, self.dynamics, self.subset, self.ego_token,
                                             self.replays, self.layout)  # fmt: skip


def run(cfg: TokeniseConfig, progress: Progress | None = None) -> dict:
    """Write the shards and manifest into cfg.target (resuming finished shards); returns the manifest."""
    return write_tokens(cfg.store, cfg.split, cfg.dynamics, cfg.subset, cfg.target, cfg.chunk, cfg.ego_token,
                        cfg.device, progress, cfg.replays, cfg.layout)  # fmt: skip
