#!/usr/bin/env bash
# The SNE-Sampling experiments of docs/results.md (issue 13), CPU only: PPO (and, cheaper, IL) on
# SNE-sampled against random subsets of a synthetic pool of 10,000 training scenarios, K = 100 and
# 400, two seeds each (the seed draws the subset and seeds the training). The validation split is
# the synthetic benchmark's 200 (data/bench, from scripts/il_synthetic.sh), so every number is
# comparable with the IL and PPO tables. Sections can be run alone:
#   bash scripts/sne_synthetic.sh [data] [subsets] [ppo] [il] [eval] [shift] [report]
# Training runs stop after MAX_MINUTES (default 60) and a re-run resumes them where they stopped.
set -euo pipefail
source "$(dirname "$0")/runs.sh"
ECD=${ECD:-.venv/bin/ecd}
S=data/pool-store
R=runs/bench
P=runs/sne
SEEDS=${SEEDS:-0 1}
KS=${KS:-100 400}
MAX_MINUTES=${MAX_MINUTES:-60}  # a run stopped by it resumes on the next call (40 was too short on a loaded machine)
IL_STEPS=${IL_STEPS:-2500}
STEPS=${*:-data subsets ppo eval report}
mkdir -p $P
for step in $STEPS; do case $step in
data)  # 10,000 training scenarios from networks the benchmark never saw (seed 2), the benchmark's 200 val
  [ -f data/pool10k/summary.json ] || $ECD synth --out data/pool10k --train 10000 --val 4 --seed 2 --workers 2
  [ -f $S/manifest.json ] && grep -q '"train"' $S/manifest.json || \
      $ECD ingest data/pool10k/train.tfrecord --out $S --split train --workers 2
  grep -q '"val"' $S/manifest.json || $ECD ingest data/bench/val.tfrecord --out $S --split val --workers 2 ;;
subsets)  # the IL-bicycle checkpoint's latents of the pool, then the subsets (the whole pool: M = N = 10,000)
  $ECD embed --store $S --split train --checkpoint $R/il-bicycle/checkpoint --device cpu --out $P/emb-train
  for k in $KS; do for s in $SEEDS; do
    [ -f $P/sne-$k-s$s.json ] || $ECD sample --method sne --k $k --seed $s --store $S --embeddings $P/emb-train \
        --out $P/sne-$k-s$s.json
    [ -f $P/random-$k-s$s.json ] || $ECD sample --method random --k $k --seed $s --store $S --out $P/random-$k-s$s.json
  done; done ;;
ppo)  # PPO-bicycle from IL-bicycle on each subset, ecd's defaults, the same budget for all
  for k in $KS; do for s in $SEEDS; do for m in sne random; do
    out=$P/ppo-$m-$k-s$s
    finished $out && continue
    resume=$(resume_flag $out)  # (none saved yet: starts over)
    $ECD train ppo --store $S --subset $P/$m-$k-s$s.json --init $R/il-bicycle/checkpoint --out $out \
        --seed $s --total-steps 409600 --val-every 10 --val-limit 100 --max-minutes $MAX_MINUTES --device cpu \
        --anchor-coef 0 $resume  # the rows of docs/results.md predate the anchor default (issue 28)
  done; done; done ;;
il)  # the cheaper question: IL-bicycle trained on each subset alone, the IL issue's recipe (tiny, batch 128,
  # lr 5e-4 cosine) at IL_STEPS optimiser steps (default 2,500, the fractions study's short budget; 10,000 is
  # its long one): epochs = IL_STEPS x 1.6 / K, as a scenario gives ~80 samples and a batch is 128
  for k in $KS; do for s in $SEEDS; do for m in sne random; do
    out=$P/il-$m-$k-s$s
    finished $out && continue
    resume=; [ -f $out/checkpoint/trainer.pt ] && resume=--resume
    $ECD train il --dynamics bicycle --store $S --subset $P/$m-$k-s$s.json --seed $s --out $out \
        --preset tiny --batch-size 128 --lr 5e-4 --lr-schedule cosine --epochs $((IL_STEPS * 16 / 10 / k)) --val-every 0 \
        --max-minutes $MAX_MINUTES --device cpu $resume
  done; done; done ;;
eval)  # both agent settings, all 200 validation scenarios, the last checkpoints
  for run in $P/ppo-* $P/il-*; do [ -d $run/checkpoint ] || continue; for a in log reactive; do
    e=$P/eval-$(basename $run)-$a
    [ -f $e/summary.json ] || $ECD eval --store $S --split val --planners $run/checkpoint --agents $a --device cpu --out $e
  done; done ;;
shift)  # the paper's finding (4): IL-bicycle and the K = 400 PPO runs with reactive agents under a position-only
  # (5 m), a yaw-only (20 deg) and the HEAVY (5 m, 20 deg) Ego-Shift; the same draws for every planner
  for run in $R/il-bicycle $P/ppo-*-400-s*; do [ -d $run/checkpoint ] || continue
    for m in "axis 5 0" "yaw 0 20" "both 5 20"; do set -- $m
      e=$P/shift-$(basename $run)-$1
      [ -f $e/summary.json ] || $ECD eval --store $S --split val --planners $run/checkpoint --agents reactive \
          --shift $1 --max-xy $2 --max-yaw-deg $3 --device cpu --out $e
    done
  done ;;
report)  # every run against IL-bicycle (both settings), then SNE against random, paired per seed and K
  for a in log reactive; do
    # shellcheck disable=SC2046
    $ECD report $R/eval-il-bicycle-$a $(ls -d $P/eval-*-$a 2>/dev/null) --baseline il-bicycle:il-bicycle \
        --out $P/report-$a
  done
  for t in ppo il; do $ECD report --mode sne-vs-random $P --trainer $t --out $P/sne-vs-random-$t; done
  for m in axis yaw both; do  # the shift step's runs: AR lost to each shift, PPO against IL-bicycle, paired
    [ -f $P/shift-il-bicycle-$m/summary.json ] || continue
    args="$R/eval-il-bicycle-reactive $P/shift-il-bicycle-$m"
    for e in $P/eval-ppo-*-400-s*-reactive; do r=$(basename $e -reactive); r=${r#eval-}
      [ -f $P/shift-$r-$m/summary.json ] && args="$args $e $P/shift-$r-$m"
    done
    # shellcheck disable=SC2086
    $ECD report --mode robustness $args --out $P/robustness-$m
  done ;;
esac; done
