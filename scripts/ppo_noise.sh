#!/usr/bin/env bash
# Issue 28: the sampled IL policy (PPO's il-mean start) at several initial spreads (accel m/s², curvature 1/m),
# against the deterministic IL, on 200 held-out benchmark training scenarios (not in K = 400, not the val split),
# log agents. Usage: bash scripts/ppo_noise.sh [CKPT]   (default: the fast IL-bicycle); SEEDS (default "0 1").
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
S=data/bench-store
CK=${1:-runs/bench/il-bicycle-fast/checkpoint}
O=runs/calib/$(basename "$(dirname "$CK")")
H=runs/recipe/held200.json
[ -f $H ] || { $ECD sample --store $S --k 400 --seed 0 --out runs/recipe/k400.json
               $ECD sample --store $S --k 200 --seed 1 --exclude runs/recipe/k400.json --out $H; }
mkdir -p $O
ev() { local out=$1; shift; [ -f $out/summary.json ] || $ECD eval --store $S --split train --subset $H --device cpu "$@" --out $out >/dev/null; }
ev $O/mean --planners $CK
for seed in ${SEEDS:-0 1}; do
  for std in 0.5,0.005 0.5,0.001 0.1,0.005 0.25,0.0025 0.1,0.001 0.05,0.0005 0.5,0.0005 0.5,0.0002 1,0.0005; do
    ev $O/std-$std-s$seed --planners $CK --sample --sample-std $std --seed $seed
  done
done
for f in $O/*/summary.csv; do tail -n +2 "$f" | cut -d, -f1,7-13 | sed "s|^|$(basename "$(dirname "$f")"),|"; done
