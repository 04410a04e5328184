#!/usr/bin/env bash
# Outputs unchanged across a refactor (issue 41): one small set of stages run at a base commit, then
# again at the working tree from the first runs' own records, compared file by file.
#
#   bash scripts/outputs_unchanged.sh base [COMMIT]   # runs at COMMIT (default f151625) into /tmp/ecd-outputs/base
#   bash scripts/outputs_unchanged.sh again           # re-runs from those records into /tmp/ecd-outputs/again, compares
#
# The base commands use the option names of f151625's CLI (before issue 41 renamed them).
# Compared: token shards and eval episodes (polars frames equal), IL and PPO weights (every tensor
# equal), weights_sha256 and run fingerprints. Needs data/bench-store (scripts/runs.sh makes it).
set -euo pipefail
HERE=$(cd "$(dirname "$0")/.." && pwd)
ROOT=/tmp/ecd-outputs
S=$HERE/data/bench-store
export OMP_NUM_THREADS=1
PY=$HERE/.venv/bin/python
ecd_at() { (cd "$1" && PYTHONPATH="$1" "$PY" -c 'import sys; from cli import app; sys.argv[0] = "ecd"; app()' "${@:2}"); }
mkdir -p $ROOT
"$PY" - "$ROOT/k24.json" <<'PY'
import json, sys
from pipeline.store.loader import ScenarioStore
json.dump({"ids": ScenarioStore("data/bench-store").ids("train")[:24], "k": 24, "method": "first"}, open(sys.argv[1], "w"))
PY
case "$1" in
base)
  commit=${2:-f151625}
  rm -rf $ROOT/src $ROOT/base
  git -C "$HERE" worktree add --force --detach $ROOT/src "$commit" >/dev/null
  B=$ROOT/base W=$ROOT/src
  ecd_at $W tokenise --store $S --subset $ROOT/k24.json --layout path-clock --replays 1 --replay-stop 2 --out $B/tokens --device cpu
  ecd_at $W train il --store $S --tokens $B/tokens --preset tiny --epochs 2 --batch-size 256 --val-every 1 --val-limit 8 \
    --out $B/il --device cpu --layout path-clock
  ecd_at $W train ppo --store $S --init $B/il/checkpoint --subset $ROOT/k24.json --preset tiny --num-envs 16 \
    --rollout-steps 10 --total-steps 640 --minibatch-size 80 --value-warmup 1 --val-every 2 --val-limit 8 --reward carl \
    --progress-weight 1 --progress-form levels --reward-weights 1,-0.5,-1,-1 --out $B/ppo --device cpu
  ecd_at $W eval --store $S --planner $B/ppo/checkpoint,$B/il/checkpoint,idm --agents reactive --limit 12 --shift both \
    --max-xy 2 --max-yaw 10 --reward carl --out $B/eval --device cpu
  git -C "$HERE" worktree remove --force $ROOT/src ;;
again)
  B=$ROOT/base N=$ROOT/again
  rm -rf $N
  ecd_at $HERE tokenise --config $B/tokens/plan.json --out $N/tokens --device cpu
  ecd_at $HERE train il --config $B/il/config.json --out $N/il --device cpu
  ecd_at $HERE train ppo --config $B/ppo/config.json --out $N/ppo --device cpu
  ecd_at $HERE eval --config $B/eval/config.json --out $N/eval --device cpu >/dev/null
  "$PY" - $B $N <<'PY'
import json, sys
from pathlib import Path
import polars as pl, torch
a, b = map(Path, sys.argv[1:3])
bad = 0
for pa in sorted(a.rglob("*")):
    pb = b / pa.relative_to(a)
    if pa.suffix == ".parquet":
        ok = pb.exists() and pl.read_parquet(pa).equals(pl.read_parquet(pb))
    elif pa.name == "model.pt":
        x, y = (torch.load(p, weights_only=True) for p in (pa, pb))
        ok = x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)
    elif pa.name in ("config.json", "summary.json") and pa.parent.name in ("il", "ppo", "eval"):
        key = "fingerprint" if pa.name == "config.json" else "weights_sha256"
        if key not in json.loads(pa.read_text()):
            continue
        ok = json.loads(pa.read_text())[key] == json.loads(pb.read_text())[key]
    else:
        continue
    print("same" if ok else "DIFFERENT", pa.relative_to(a))
    bad += not ok
print("all same" if not bad else f"{bad} differ")
sys.exit(1 if bad else 0)
PY
  ;;
*) echo "usage: $0 base [COMMIT] | again" >&2; exit 2 ;;
esac
