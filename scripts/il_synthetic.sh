#!/usr/bin/env bash
# The IL experiments of docs/results.md on the synthetic benchmark (data/bench-store: 1,600 train,
# 200 val scenarios from `ecd synth --out data/bench --train 1600 --val 200 --seed 1`), CPU only.
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
S=data/bench-store
R=runs/bench
mkdir -p $R
[ -f $S/manifest.json ] || { $ECD synth --out data/bench --train 1600 --val 200 --seed 1
  $ECD ingest data/bench/train.tfrecord --out $S --split train; $ECD ingest data/bench/val.tfrecord --out $S --split val; }
# reference planners
for a in log reactive; do
  $ECD eval --store $S --split val --planner expert,constant-velocity,idm --agents $a --out $R/ref-$a --device cpu
done
# IL, both action spaces, tiny preset, cosine decay over 10 epochs (~18 CPU minutes each)
for d in waypoints bicycle; do
  $ECD train --policy il --dynamics $d --store $S --preset tiny --batch-size 128 --lr 5e-4 --lr-schedule cosine \
      --epochs 10 --max-minutes 20 --val-every 1 --out $R/il-$d --device cpu
  for a in log reactive; do
    $ECD eval --store $S --split val --planner $R/il-$d/checkpoint --agents $a --out $R/eval-il-$d-$a --device cpu
  done
done
# AR against the fraction of training data (waypoints; ~2,500-3,000 optimiser steps each)
for spec in "160 25" "400 10" "800 5" "1600 3"; do
  set -- $spec
  $ECD sample --store $S --k $1 --seed 0 --out $R/subset-$1.json
  $ECD train --policy il --dynamics waypoints --store $S --subset $R/subset-$1.json --preset tiny --batch-size 128 \
      --lr 5e-4 --lr-schedule cosine --epochs $2 --val-every 0 --out $R/frac-$1 --device cpu
  $ECD eval --store $S --split val --planner $R/frac-$1/checkpoint --agents log --out $R/eval-frac-$1 --device cpu
done
