#!/usr/bin/env bash
# How long evaluating all of WOMD's 44,097 validation scenarios with reactive (IDM) agents takes on
# one GPU, extrapolated from a measured subset (issue 15; target <= 10 min on one H100; Waymax's
# paper reports < 2 min on 8 V100s). Run from the repository root with ecd installed (CUDA torch):
#   bash scripts/gpu_eval_womd.sh                        # N posed copies of the shared real record
#   STORE=/data/womd-val-store SPLIT=val bash scripts/gpu_eval_womd.sh   # a real validation store
# Knobs: N (scenarios timed, default 2048), BATCHES (eval batch sizes, default "256 1024"),
# DEVICE (default cuda), CHECKPOINT (an EasyChauffeur checkpoint; default an untrained `paper` model: the weights do not
# change the cost), OUT (default runs/gpu-eval-womd). Prints one line per batch size and writes
# OUT/gpu_eval_womd.md.
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
PY=${PY:-.venv/bin/python}
N=${N:-2048}
BATCHES=${BATCHES:-"256 1024"}
OUT=${OUT:-runs/gpu-eval-womd}
SOURCE=${SOURCE:-../shared/data/womd/motion_data_one_example.tfrecord}
DEVICE=${DEVICE:-cuda}  # DEVICE=cpu N=8 is a quick check of the script itself
TOTAL=44097
mkdir -p "$OUT"
if command -v nvidia-smi > /dev/null; then
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
fi

if [[ -z "${STORE:-}" ]]; then
    STORE="$OUT/store"
    SPLIT=val
    if [[ ! -f "$STORE/manifest.json" ]]; then
        "$PY" -c "from pathlib import Path; from pipeline.bench.ingest_bench import replicate; \
replicate(Path('$SOURCE'), $N, Path('$OUT/copies.tfrecord'))"
        "$ECD" ingest "$OUT/copies.tfrecord" --out "$STORE" --split val --workers "$(nproc)"
        rm -f "$OUT/copies.tfrecord"
    fi
fi
SPLIT=${SPLIT:-val}

if [[ -z "${CHECKPOINT:-}" ]]; then
    CHECKPOINT="$OUT/untrained-paper"
    if [[ ! -d "$CHECKPOINT" ]]; then
        "$PY" - "$CHECKPOINT" <<'EOF'
import sys, torch
from model.checkpoint import save_checkpoint
from model.network import EasyChauffeur
from model.tokens import TokenLayout
from sim.choices import Dynamics
torch.manual_seed(0)
model = EasyChauffeur("paper", Dynamics.BICYCLE)
save_checkpoint(sys.argv[1], model, TokenLayout.for_dynamics(Dynamics.BICYCLE), {"policy": "untrained"})
EOF
    fi
fi

report="$OUT/gpu_eval_womd.md"
{
    echo "| batch | scenarios | seconds | episodes/s | extrapolated to $TOTAL [min] |"
    echo "|---|---|---|---|---|"
} > "$report"
for B in $BATCHES; do
    run="$OUT/eval-b$B"
    rm -rf "$run"
    "$ECD" eval --store "$STORE" --split "$SPLIT" --planners "$CHECKPOINT" --agents reactive --limit "$N" \
        --batch "$B" --device "$DEVICE" --out "$run" > "$run.log" 2>&1 || { tail -5 "$run.log"; exit 1; }
    "$PY" - "$run/timing.json" "$B" "$TOTAL" >> "$report" <<'EOF'
import json, sys
t = json.load(open(sys.argv[1]))
rate = t["episodes"] / t["seconds"]
print(f"| {sys.argv[2]} | {t['episodes']} | {t['seconds']:.1f} | {rate:.1f} | {int(sys.argv[3]) / rate / 60:.1f} |")
EOF
done
cat "$report"
