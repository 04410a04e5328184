#!/usr/bin/env bash
# Issue 29: SNE-Sampling against random subsets where the paper says it matters, on a long-tailed pool, and the same
# protocol on the uniform pool of issue 13, so that both pools share one recipe and one validation split.
#   POOL=longtail  10,000 training scenarios of `ecd synth --mix long-tail` (seed 3; docs/synth.md)
#   POOL=uniform   the 10,000 of issue 13's pool (seed 2, every family in turn, no caps)
# Both are evaluated on the same 640 validation scenarios of `--val-mix balanced` (seed 3's validation networks),
# which hold enough of every intention class and family for the per-class tables.
# Per pool: IL-bicycle (fast preset) on the whole pool, the encoder whose latents SNE maps and the start of every
# PPO run; SNE and random subsets, K = 100 and 400, seeds 0 and 1; IL-bicycle trained on each subset alone
# (IL_STEPS optimiser steps); PPO-bicycle from the pool's IL on each subset (PPO_STEPS env-steps, ecd's defaults:
# the anchor of issue 28); every final checkpoint in both agent settings; the paired SNE - random tables, overall
# and per class, and the coverage table.
# Usage: POOL=longtail bash scripts/sne_longtail.sh [data] [il-pool] [subsets] [il] [ppo] [eval] [report]
# Training runs stop after MAX_MINUTES (default 40) and a re-run resumes them.
set -euo pipefail
source "$(dirname "$0")/runs.sh"
ECD=${ECD:-.venv/bin/ecd}
POOL=${POOL:-longtail}
case $POOL in
  longtail) D=data/longtail; S=data/longtail-store
            synth=(--train 10000 --val 640 --seed 3 --mix long-tail --val-mix balanced --max-runs 600) ;;
  uniform) D=data/pool10k; S=data/pool-store; synth=(--train 10000 --val 4 --seed 2) ;;  # (its 4 val: unused)
  *) echo "POOL must be longtail or uniform" >&2; exit 2 ;;
esac
VAL=data/longtail/val.tfrecord  # the balanced validation split, for both pools
P=runs/sne-$POOL
SEEDS=${SEEDS:-0 1}
KS=${KS:-100 400}
MAX_MINUTES=${MAX_MINUTES:-40}
IL_STEPS=${IL_STEPS:-5000}
PPO_STEPS=${PPO_STEPS:-1000000}
IL=$P/il-pool
mkdir -p $P
for step in ${*:-data il-pool subsets il ppo eval report}; do case $step in
data)
  [ -f $D/summary.json ] || $ECD synth --out $D "${synth[@]}" --workers 2
  [ -f $VAL ] || { echo "$VAL: make the long-tailed pool first (POOL=longtail ... data)" >&2; exit 2; }
  grep -q '"train"' $S/manifest.json 2>/dev/null || $ECD ingest $D/train.tfrecord --out $S --split train --workers 2
  grep -q '"val"' $S/manifest.json || $ECD ingest $VAL --out $S --split val --workers 2 ;;
il-pool)  # IL-bicycle on the whole pool: the fast preset, the benchmark's recipe, 2 epochs (~12,500 steps)
  finished $IL || $ECD train il --dynamics bicycle --store $S --preset fast --batch-size 128 --lr 5e-4 \
      --lr-schedule cosine --epochs 2 --val-every 0 --out $IL --max-minutes $MAX_MINUTES --device cpu \
      $( [ -f $IL/checkpoint/trainer.pt ] && echo --resume ) ;;
subsets)  # the pool IL's latents of every training scenario, then K of them by each method (M = N = 10,000)
  [ -f $P/emb-train/manifest.json ] || $ECD embed --store $S --split train --checkpoint $IL/checkpoint \
      --device cpu --out $P/emb-train
  for k in $KS; do for s in $SEEDS; do
    [ -f $P/sne-$k-s$s.json ] || $ECD sample --method sne --k $k --seed $s --store $S --embeddings $P/emb-train \
        --out $P/sne-$k-s$s.json
    [ -f $P/random-$k-s$s.json ] || $ECD sample --method random --k $k --seed $s --store $S --out $P/random-$k-s$s.json
  done; done ;;
il)  # IL-bicycle on each subset alone, the same recipe and IL_STEPS optimiser steps for every K:
  # epochs = IL_STEPS x 128 / (80 K), a scenario giving ~80 samples
  for k in $KS; do for s in $SEEDS; do for m in sne random; do
    out=$P/il-$m-$k-s$s
    finished $out && continue
    resume=; [ -f $out/checkpoint/trainer.pt ] && resume=--resume
    $ECD train il --dynamics bicycle --store $S --subset $P/$m-$k-s$s.json --seed $s --out $out --preset fast \
        --batch-size 128 --lr 5e-4 --lr-schedule cosine --epochs $((IL_STEPS * 128 / 80 / k)) --val-every 0 \
        --max-minutes $MAX_MINUTES --device cpu $resume
  done; done; done ;;
ppo)  # PPO-bicycle from the pool's IL on each subset, ecd's defaults (the anchor included), no model selection
  for k in $KS; do for s in $SEEDS; do for m in sne random; do
    out=$P/ppo-$m-$k-s$s
    finished $out && continue
    $ECD train ppo --preset fast --store $S --subset $P/$m-$k-s$s.json --init $IL/checkpoint --out $out --seed $s \
        --total-steps $PPO_STEPS --val-every 0 --max-minutes $MAX_MINUTES --device cpu $(resume_flag $out)
  done; done; done ;;
eval)  # every final checkpoint and the pool IL, both agent settings, the 640 balanced validation scenarios
  for run in $IL $P/il-*-s* $P/ppo-*-s*; do [ -d $run/checkpoint ] || continue; for a in log reactive; do
    e=$P/eval-$(basename $run)-$a
    [ -f $e/summary.json ] || $ECD eval --store $S --split val --planners $run/checkpoint --agents $a --device cpu \
        --out $e >/dev/null
  done; done ;;
report)  # SNE - random per trainer (overall, per class, class mean), every run against the pool IL, coverage
  for t in ppo il; do $ECD report --mode sne-vs-random $P --trainer $t --out $P/sne-vs-random-$t; done
  for a in log reactive; do
    # shellcheck disable=SC2046
    $ECD report $P/eval-il-pool-$a $(ls -d $P/eval-{il,ppo}-*-s*-$a 2>/dev/null) --baseline "il-bicycle:il-pool" \
        --out $P/report-$a
  done
  # the validation split's latents from the same encoder, for the distance from each class to each subset
  [ -f $P/emb-val/manifest.json ] || $ECD embed --store $S --split val --checkpoint $IL/checkpoint --device cpu \
      --out $P/emb-val
  .venv/bin/python scripts/sne_coverage.py $P/emb-train $P --queries $P/emb-val > $P/coverage.md ;;
*) echo "unknown step $step" >&2; exit 2 ;;
esac; done
