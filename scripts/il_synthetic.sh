#!/usr/bin/env bash
# The IL experiments of docs/results.md on the synthetic benchmark (data/bench-store: 1,600 train,
# 200 val scenarios from `ecd synth --out data/bench --train 1600 --val 200 --seed 1`), CPU only.
# Sections can be run alone: bash scripts/il_synthetic.sh [refs] [il] [il-fast] [ablation] [fractions] [fractions-long] [shift] [report]
# Every evaluation is written twice: OUT under the full-episode protocol (the default, the published
# numbers' protocol) and OUT-arrival under end-at-arrival (the paper's text), docs/evaluation.md.
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
S=data/bench-store
R=runs/bench
STEPS=${*:-refs il ablation fractions fractions-long shift report}
mkdir -p $R
[ -f $S/manifest.json ] || { $ECD synth --out data/bench --train 1600 --val 200 --seed 1
  $ECD ingest data/bench/train.tfrecord --out $S --split train; $ECD ingest data/bench/val.tfrecord --out $S --split val; }
# the training recipe (tiny preset, batch 128, lr 5e-4 with cosine decay); a finished run is skipped
train() {  # train OUT DYNAMICS EPOCHS VAL_EVERY [extra train options...]  (PRESET=fast for the fast preset)
  local out=$1 d=$2 epochs=$3 val=$4; shift 4
  [ -f $R/$out/summary.json ] || $ECD train il --dynamics $d --store $S --preset ${PRESET:-tiny} --batch-size 128 \
      --lr 5e-4 --lr-schedule cosine --epochs $epochs --val-every $val --out $R/$out --device cpu "$@"
}
# one evaluation under both protocols
ev() {  # ev OUT [eval options...]
  local out=$1; shift
  $ECD eval --store $S --split val --device cpu "$@" --out $R/$out
  $ECD eval --store $S --split val --device cpu "$@" --protocol end-at-arrival --out $R/$out-arrival
}
# a run with the 20-minute cap and its evaluation in both agent settings
il() {  # il OUT DYNAMICS EPOCHS VAL_EVERY [extra train options...]
  local out=$1
  train "$@" --max-minutes 20
  for a in log reactive; do
    ev eval-$out-$a --planners $R/$out/checkpoint --agents $a
  done
}
for step in $STEPS; do case $step in
refs)  # reference planners
  for a in log reactive; do
    ev ref-$a --planners expert,constant-velocity,idm --agents $a
  done ;;
il)  # both action spaces, the default loss (the paper's weights on normalised actions), 10 epochs (~16 CPU min each)
  il il-bicycle bicycle 10 1
  il il-waypoints delta 10 1 ;;  # delta: the paper's waypoint action space
il-fast)  # the same two runs with the fast preset (late-fusion encoder, model/network.py), the same recipe,
  # all 10 epochs (no 20-minute cap: the rows compare the models, not the minutes); a stopped run resumes
  for spec in "il-bicycle-fast bicycle" "il-waypoints-fast delta"; do
    set -- $spec
    resume=; [ -f $R/$1/config.json ] && resume=--resume  # a stopped run continues
    [ -f $R/$1/summary.json ] || PRESET=fast train $1 $2 10 1 $resume
    for a in log reactive; do ev eval-$1-$a --planners $R/$1/checkpoint --agents $a; done
  done ;;
ablation)  # the paper's weights on raw actions
  il il-bicycle-raw bicycle 10 1 --loss-units raw
  il il-waypoints-raw delta 10 1 --loss-units raw ;;
fractions)  # AR against the fraction of training data (waypoints; 320,000-384,000 samples each)
  for spec in "160 25" "400 10" "800 5" "1600 3"; do
    set -- $spec
    $ECD sample --store $S --k $1 --seed 0 --out $R/subset-$1.json
    train frac-$1 delta $2 0 --subset $R/subset-$1.json
    ev eval-frac-$1 --planners $R/frac-$1/checkpoint --agents log
  done ;;
fractions-long)  # the same subsets at the main runs' 10,000 optimiser steps (1,600: il-waypoints itself)
  for k in ${FRACTIONS_LONG:-160 400 800}; do  # epochs = 10 x 1600 / K
    set -- $k $((16000 / k))
    [ -f $R/subset-$1.json ] || $ECD sample --store $S --k $1 --seed 0 --out $R/subset-$1.json  # as in fractions
    train frac-long-$1 delta $2 0 --subset $R/subset-$1.json
    ev eval-frac-long-$1 --planners $R/frac-long-$1/checkpoint --agents log
  done ;;
shift)  # Ego-Shifting LIGHT (1 m, 4 deg) and HEAVY (5 m, 20 deg), reactive agents
  for m in "light 1 4" "heavy 5 20"; do
    set -- $m
    ev shift-$1 --planners expert,constant-velocity,idm,$R/il-bicycle/checkpoint,$R/il-waypoints/checkpoint \
        --agents reactive --shift both --max-xy $2 --max-yaw-deg $3
  done ;;
report)  # the tables of docs/results.md, under both protocols, from the runs made so far (the plot: scripts/plot_fractions.py)
  have() { for d in "$@"; do [ -f $d/summary.json ] && echo $d; done; true; }
  for tail in "" -arrival; do
    runs=$(for a in log reactive; do
      have $R/ref-$a$tail $R/eval-il-bicycle-$a$tail $R/eval-il-waypoints-$a$tail $R/eval-il-bicycle-raw-$a$tail \
          $R/eval-il-waypoints-raw-$a$tail $R/eval-il-bicycle-fast-$a$tail $R/eval-il-waypoints-fast-$a$tail
    done)
    [ -n "$runs" ] && $ECD report $runs --baseline constant-velocity --out $R/report-il$tail
    runs=$(have $R/ref-reactive$tail $R/eval-il-bicycle-reactive$tail $R/eval-il-waypoints-reactive$tail \
        $R/shift-light$tail $R/shift-heavy$tail)
    [ -n "$runs" ] && $ECD report $runs --baseline constant-velocity --out $R/report-shift$tail
  done ;;
*) echo "unknown step $step" >&2; exit 2 ;;
esac; done
