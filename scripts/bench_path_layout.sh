#!/usr/bin/env bash
# The path layout's cost against the paper's (docs/benchmarks.md, "The path layout's cost"; issue 39), the
# two layouts alternating (A B A B ...), one torch thread, on an otherwise idle machine:
#   PPO end to end, `fast` at N = 256 (the issue's measure) and `tiny` at 64 (the quickstart's), from the IL
#   checkpoints of scripts/turns.sh (base: the paper's layout; path-stop: the path layout) as PPO's start;
#   closed-loop episodes of the `tiny` checkpoints, reactive agents, the 200 validation scenarios.
#   bash scripts/bench_path_layout.sh [PAIRS]   (default 3) -> runs/bench-obs/layout.log
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
S=data/bench-store
R=runs/turns
OUT=runs/bench-obs
pairs=${1:-3}
mkdir -p $OUT
export OMP_NUM_THREADS=1
for pair in $(seq 1 "$pairs"); do
  for arm in base path-stop; do
    echo "== $pair $arm fast"
    $ECD bench ppo --store $S --envs 256 --preset fast --iterations 4 --device cpu \
      --init $R/$arm-bicycle-fast-s0/checkpoint | grep '^| fast'
    echo "== $pair $arm tiny"
    $ECD bench ppo --store $S --envs 64 --preset tiny --iterations 4 --device cpu \
      --init $R/$arm-bicycle-tiny-s0/checkpoint | grep '^| tiny'
    echo "== $pair $arm eval"
    rm -rf $OUT/eval-$arm
    $ECD eval --store $S --split val --device cpu --planners $R/$arm-bicycle-tiny-s0/checkpoint --agents reactive \
      --out $OUT/eval-$arm | grep 'episodes simulated'
  done
done 2>&1 | tee $OUT/layout.log
