#!/usr/bin/env bash
# Issue 28's recipe run: PPO-bicycle from the IL-bicycle of the same preset on K = 400 of the 1,600 benchmark
# training scenarios (runs/recipe/k400.json), model selection on 200 held-out training scenarios
# (runs/recipe/held200.json), then RUN/best evaluated on the 200 validation scenarios in both agent settings and
# both protocols, and under HEAVY Ego-Shifting (reactive), paired against the IL start.
# Usage: bash scripts/ppo_recipe.sh PRESET [train|eval|report]...   e.g.  bash scripts/ppo_recipe.sh fast train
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
for step in ${*:-train eval report}; do case $step in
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
  for a in log reactive; do ev $P/eval-il-$a --planner $IL/checkpoint --agents $a; done
  ev $P/shift-il-heavy --planner $IL/checkpoint --agents reactive --shift both --max-xy 5 --max-yaw 20
  for s in $SEEDS; do
    finished $P/ppo-s$s || continue
    for a in log reactive; do ev $P/eval-ppo-s$s-$a --planner $P/ppo-s$s/best --agents $a; done
    ev $P/shift-ppo-s$s-heavy --planner $P/ppo-s$s/best --agents reactive --shift both --max-xy 5 --max-yaw 20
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
