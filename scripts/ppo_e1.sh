#!/usr/bin/env bash
# Issue 28, E1 (evaluation only): does the trained reward prefer slow driving? IL-bicycle and PPO-bicycle (the
# levers' base arm at 1 M env-steps), each deterministic and sampled, on the K = 400 training scenarios (log
# agents), with each episode's return under the three reward forms (`ecd eval --reward`, with the form's training
# episode ends) beside AR/PR. `authors` episodes run their full length, so its evaluation gives the metrics too.
# Usage: bash scripts/ppo_e1.sh [SEED...]   (the PPO runs' seeds; default 0 1)
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
S=data/bench-store
O=runs/e1
IL=runs/bench/il-bicycle-fast/checkpoint
mkdir -p $O
ev() {  # ev NAME [planner options]: the three reward forms
  local name=$1; shift
  for form in authors bounded carl; do
    [ -f $O/$name-$form/summary.json ] || $ECD eval --store $S --split train --subset runs/recipe/k400.json \
        --device cpu --reward.form $form "$@" --out $O/$name-$form >/dev/null
  done
}
ev il --planners $IL
ev il-sampled --planners $IL --sample --sample-std 0.5,0.005
ev il-sampled-narrow --planners $IL --sample --sample-std 0.5,0.00075
for s in ${*:-0 1}; do
  ck=runs/levers/base-s$s/checkpoint
  [ -f $ck/config.json ] || continue
  ev ppo-base-s$s --planners $ck
  ev ppo-base-s$s-sampled --planners $ck --sample
done
