#!/usr/bin/env bash
# Issue 28's recipe run: PPO-bicycle from the IL-bicycle of the same preset on K = 400 of the 1,600 benchmark
# training scenarios (runs/recipe/k400.json), model selection on 200 held-out training scenarios
# (runs/recipe/held200.json), then RUN/best evaluated on the 200 validation scenarios in both agent settings and
# both protocols, and under HEAVY Ego-Shifting (reactive), paired against the IL start.
# Usage: bash scripts/ppo_recipe.sh PRESET [start|train|eval|report]...   e.g.  bash scripts/ppo_recipe.sh fast train
#   start (on a fresh checkout): the benchmark store, the subset manifests from results/ppo-levers, and the IL start
#   (fast: results/il-fast's checkpoint; tiny: results/il-tiny's, else trained with scripts/il_synthetic.sh's recipe,
#   10 epochs, no cap: two such trainings of 2026-12-18 and -21 parted after the first epoch, so a resumed tiny run
#   needs the copy it started from)
#   SEEDS (default "0 1"), STEPS (default: fast 16 M, tiny 4 M), MAX_MINUTES per run and invocation (default 40),
#   RECIPE: options on top of ecd's defaults. The runs of docs/ppo-experiments.md passed "--anchor-coef 1", the
#   default since (the same configuration, the same fingerprint).
set -euo pipefail
source "$(dirname "$0")/runs.sh"
ECD=${ECD:-.venv/bin/ecd}
S=data/bench-store
preset=$1; shift
case $preset in
  fast) IL=runs/bench/il-bicycle-fast; steps=16000000 ;;
  tiny) IL=runs/bench/il-bicycle; steps=4000000 ;;
  *) echo "preset must be fast or tiny" >&2; exit 2 ;;
esac
P=runs/recipe/$preset
SEEDS=${SEEDS:-0 1}
STEPS=${STEPS:-$steps}
MAX_MINUTES=${MAX_MINUTES:-40}
read -r -a RECIPE <<< "${RECIPE:-}"
mkdir -p $P
ev() {  # ev OUT [eval options...]: one evaluation under both protocols, on the validation split
  local out=$1; shift
  [ -f $out/summary.json ] || $ECD eval --store $S --split val --device cpu "$@" --out $out >/dev/null
  [ -f $out-arrival/summary.json ] || $ECD eval --store $S --split val --device cpu "$@" --protocol end-at-arrival \
      --out $out-arrival >/dev/null
}
for step in ${*:-start train eval report}; do case $step in
start)
  [ -f $S/manifest.json ] || { $ECD synth --out data/bench --train 1600 --val 200 --seed 1
    $ECD ingest data/bench/train.tfrecord --out $S --split train; $ECD ingest data/bench/val.tfrecord --out $S --split val; }
  for m in k400 held200; do [ -f runs/recipe/$m.json ] || cp results/ppo-levers/$m.json runs/recipe/; done
  if [ $preset = fast ]; then
    [ -d $IL ] || { mkdir -p runs/bench; cp -r results/il-fast/il-bicycle-fast $IL; }
  elif [ ! -d $IL ] && [ -d results/il-tiny/il-bicycle ]; then  # the start the committed tiny runs resume from
    mkdir -p runs/bench; cp -r results/il-tiny/il-bicycle $IL
  else
    finished $IL || $ECD train il --dynamics bicycle --store $S --preset tiny --batch-size 128 --lr 5e-4 \
        --lr-schedule cosine --epochs 10 --val-every 1 --out $IL --device cpu $(resume_flag $IL)
  fi ;;
train)
  for s in $SEEDS; do
    out=$P/ppo-s$s
    finished $out && continue
    resume=$(resume_flag $out)
    $ECD train ppo --preset $preset --store $S --subset runs/recipe/k400.json --init $IL/checkpoint --out $out \
        --seed $s --total-steps $STEPS --val-split train --val-subset runs/recipe/held200.json --val-every 100 \
        --max-minutes $MAX_MINUTES --device cpu $resume "${RECIPE[@]}"
  done ;;
eval)  # the IL start and each seed's RUN/best: both agent settings, HEAVY Ego-Shifting (5 m, 20 deg) with reactive agents
  for a in log reactive; do ev $P/eval-il-$a --planners $IL/checkpoint --agents $a; done
  ev $P/shift-il-heavy --planners $IL/checkpoint --agents reactive --shift both --max-xy 5 --max-yaw-deg 20
  for s in $SEEDS; do
    finished $P/ppo-s$s || continue
    for a in log reactive; do ev $P/eval-ppo-s$s-$a --planners $P/ppo-s$s/best --agents $a; done
    ev $P/shift-ppo-s$s-heavy --planners $P/ppo-s$s/best --agents reactive --shift both --max-xy 5 --max-yaw-deg 20
  done ;;
report)  # paired against the IL start, per agent setting and protocol; the HEAVY robustness comparison
  for tail in "" -arrival; do
    for a in log reactive; do
      runs="$P/eval-il-$a$tail"
      for s in $SEEDS; do runs="$runs $P/eval-ppo-s$s-$a$tail"; done
      # shellcheck disable=SC2086
      $ECD report $runs --baseline "il-bicycle:$(basename $IL)" --out $P/report-$a$tail
    done
    # shellcheck disable=SC2046
    $ECD report --mode robustness $P/eval-il-reactive$tail $P/shift-il-heavy$tail \
        $(for s in $SEEDS; do echo $P/eval-ppo-s$s-reactive$tail $P/shift-ppo-s$s-heavy$tail; done) --out $P/robustness$tail
  done ;;
*) echo "unknown step $step" >&2; exit 2 ;;
esac; done
