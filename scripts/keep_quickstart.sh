#!/usr/bin/env bash
# Copy what a quickstart's report rests on into DEST (results/quickstart/...): its report, plan,
# re-plans, stage records and every evaluation's config, summary and episodes (no store, no weights).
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
echo "kept $(du -sh "$dest" | cut -f1) in $dest"
