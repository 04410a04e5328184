#!/usr/bin/env bash
# Copy what issue 40's rows rest on from runs/anchor (scripts/ppo_anchor.sh) into results/anchor: each
# training run's config, logs (iterations.csv, validation.csv), summary (when it has one), curves and
# the weights the rows rest on (best/, or an IL run's checkpoint/: model.pt + config.json); each evaluation's config,
# summaries and episodes (runs/anchor/diag's too); the paired reports; the predictions file.
#   bash scripts/keep_anchor.sh [RUNS_DIR] [DEST]
set -euo pipefail
src=${1:-runs/anchor} dest=${2:-results/anchor}
mkdir -p "$dest"
for run in "$src"/*/ "$src"/diag/*/; do
  run=${run%/}; name=${run#"$src"/}; out=$dest/$name
  [ "$name" = buggy-env ] || [ "$name" = diag ] && continue  # kept when it was found
  [ -f "$run/config.json" ] || continue
  mkdir -p "$out"
  if [ -d "$run/checkpoint" ]; then  # a training run (one stopped before its end has no summary yet)
    for f in config.json summary.json curves.png iterations.csv validation.csv losses.csv; do
      [ -f "$run/$f" ] && cp "$run/$f" "$out"/
    done
    if [ -d "$run/best" ]; then
      mkdir -p "$out/best" && cp "$run"/best/{config.json,model.pt} "$out/best"/
    else  # an IL start (no validation): its final weights
      mkdir -p "$out/checkpoint" && cp "$run"/checkpoint/{config.json,model.pt} "$out/checkpoint"/
    fi
  elif [ -f "$run/summary.json" ]; then  # an evaluation
    cp "$run"/{config.json,summary.json,summary.md,summary_intention.csv,episodes.parquet} "$out"/
  fi
done
cp "$src"/report-*.md "$src"/report-*.csv "$src"/robustness-*.md "$src"/robustness-*.csv "$dest"/ 2>/dev/null || true
[ -d "$src/diag" ] && cp "$src"/diag/failures-* -r "$dest/diag"/ 2>/dev/null || true
mkdir -p "$dest/diagnosis" && cp runs/diag/predictions.md "$dest/diagnosis"/
