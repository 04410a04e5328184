#!/usr/bin/env bash
# Copy what issue 39's rows rest on from runs/turns (scripts/turns.sh) into results/turns: each run's
# config, summary, curves and final weights (checkpoint/model.pt + config.json, no trainer state) and
# each evaluation's config, summaries and episodes; the diagnosis JSONs of runs/diag.
#   bash scripts/keep_turns.sh [RUNS_DIR] [DEST]
set -euo pipefail
src=${1:-runs/turns} dest=${2:-results/turns}
mkdir -p "$dest"
for run in "$src"/*/; do
  run=${run%/}; name=$(basename "$run"); out=$dest/$name
  [ -f "$run/summary.json" ] || { echo "skip $run (not finished)"; continue; }
  mkdir -p "$out"
  if [ -d "$run/checkpoint" ]; then  # a training run
    cp "$run"/config.json "$run"/summary.json "$out"/
    [ -f "$run/curves.png" ] && cp "$run/curves.png" "$out"/
    mkdir -p "$out/checkpoint" && cp "$run"/checkpoint/{config.json,model.pt} "$out/checkpoint"/
  else  # an evaluation
    cp "$run"/{config.json,summary.json,summary.md,summary_intention.csv,episodes.parquet} "$out"/
  fi
done
if [ -d runs/diag ]; then
  mkdir -p "$dest/diagnosis" && cp runs/diag/*.json runs/diag/predictions.md "$dest/diagnosis"/
fi
