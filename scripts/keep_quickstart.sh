#!/usr/bin/env bash
# Copy what a quickstart's report rests on into DEST (results/quickstart/...): its report, plan,
# re-plans, stage records, every evaluation's config, summary and episodes, and the final weights of the
# learned planners (checkpoint/{config.json,model.pt}: no store, no trainer state).
#   bash scripts/keep_quickstart.sh runs/quickstart results/quickstart/steady
set -euo pipefail
run=${1:?usage: keep_quickstart.sh RUN DEST}
dest=${2:?usage: keep_quickstart.sh RUN DEST}
mkdir -p "$dest"
cp "$run/report.md" "$run/quickstart.json" "$dest/"
[ -f "$run/replans.json" ] && cp "$run/replans.json" "$dest/"
cp -r "$run/stages" "$dest/"
for d in "$run"/eval/*/; do
  name=$(basename "$d")
  mkdir -p "$dest/eval/$name"
  cp "$d/config.json" "$d/summary.json" "$d/episodes.parquet" "$dest/eval/$name/"
done
cp "$run"/eval/val-*.json "$dest/eval/" 2>/dev/null || true
for p in il-bicycle il-waypoints ppo; do
  [ -f "$run/$p/checkpoint/model.pt" ] || continue
  mkdir -p "$dest/$p/checkpoint" && cp "$run/$p/checkpoint/config.json" "$run/$p/checkpoint/model.pt" "$dest/$p/checkpoint/"
done
echo "kept $(du -sh "$dest" | cut -f1) in $dest"
