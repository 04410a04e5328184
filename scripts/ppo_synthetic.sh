#!/usr/bin/env bash
# The PPO experiments of docs/results.md on the synthetic benchmark (data/bench-store, the IL issue's
# 1,600 / 200 scenarios; make it and the IL runs with `bash scripts/il_synthetic.sh refs il shift`), CPU only.
# Sections can be run alone: bash scripts/ppo_synthetic.sh [train] [eval] [shift] [report] [why] [ablation]
# Every run stops after MAX_MINUTES (default 40) and a re-run resumes it where it stopped (bit for bit).
# STOP=N stops a run after N iterations of this invocation: the runs of docs/results.md stand at
# iteration 94 (seed 0) and 96 (seed 1), so `SEEDS=0 STOP=94` from scratch reproduces seed 0's checkpoint.
set -euo pipefail
source "$(dirname "$0")/runs.sh"
ECD=${ECD:-.venv/bin/ecd}
S=data/bench-store
R=runs/bench
P=runs/ppo
SEEDS=${SEEDS:-0 1}
MAX_MINUTES=${MAX_MINUTES:-40}
STEPS=${*:-train eval shift report}
mkdir -p $P
# PPO-bicycle on K = 400 training scenarios (runs/bench/subset-400.json: `ecd sample --k 400 --seed 0`, as in the
# IL fraction study) from the IL-bicycle checkpoint, ecd's defaults of then (docs/ppo.md), 2 M env-steps: no anchor
# (--anchor-coef 0; the default is 1 since issue 28), so that the rows of docs/results.md re-derive
train() {  # train OUT SEED [extra train options...]
  local out=$1 seed=$2; shift 2
  finished $P/$out && return 0
  local resume; resume=$(resume_flag $P/$out)  # (none saved yet: starts over)
  $ECD train ppo --store $S --subset $R/subset-400.json --init $R/il-bicycle/checkpoint --out $P/$out \
      --seed $seed --total-steps 2000000 --val-every 10 --val-limit 100 --max-minutes $MAX_MINUTES --device cpu \
      ${STOP:+--stop-after-iterations $STOP} --anchor-coef 0 $resume "$@"
}
ev() {  # ev OUT [eval options...]: one evaluation under both protocols
  local out=$1; shift
  [ -f $P/$out/summary.json ] || $ECD eval --store $S --split val --device cpu "$@" --out $P/$out
  [ -f $P/$out-arrival/summary.json ] || $ECD eval --store $S --split val --device cpu "$@" --protocol end-at-arrival \
      --out $P/$out-arrival
}
for step in $STEPS; do case $step in
train)
  for s in $SEEDS; do train ppo-s$s $s; done ;;
eval)  # RUN/checkpoint (the last), both agent settings
  for s in $SEEDS; do for a in log reactive; do ev eval-ppo-s$s-$a --planners $P/ppo-s$s/checkpoint --agents $a; done; done ;;
shift)  # Ego-Shifting LIGHT (1 m, 4 deg) and HEAVY (5 m, 20 deg), reactive agents: the same shifts as the IL runs'
  for s in $SEEDS; do for m in "light 1 4" "heavy 5 20"; do
    set -- $m
    ev shift-ppo-s$s-$1 --planners $P/ppo-s$s/checkpoint --agents reactive --shift both --max-xy $2 --max-yaw-deg $3
  done; done ;;
report)  # the tables of docs/results.md (both protocols), the robustness comparison and the curves
  for tail in "" -arrival; do
    runs=""
    for a in log reactive; do
      runs="$runs $R/ref-$a$tail $R/eval-il-bicycle-$a$tail $R/eval-il-waypoints-$a$tail"
      for s in $SEEDS; do runs="$runs $P/eval-ppo-s$s-$a$tail"; done
    done
    $ECD report $runs --baseline il-bicycle:il-bicycle --out $P/report-ppo$tail
    runs="$R/ref-reactive$tail $R/eval-il-bicycle-reactive$tail $R/shift-light$tail $R/shift-heavy$tail"
    for s in $SEEDS; do runs="$runs $P/eval-ppo-s$s-reactive$tail $P/shift-ppo-s$s-light$tail $P/shift-ppo-s$s-heavy$tail"; done
    $ECD report $runs --baseline il-bicycle:il-bicycle --out $P/report-ppo-shift$tail
  done
  il=il-bicycle:il-bicycle  # the IL runs hold several planners: name IL-bicycle's
  for tail in "" -arrival; do
    # shellcheck disable=SC2046
    $ECD report --mode robustness "$R/eval-il-bicycle-reactive$tail#$il" "$R/shift-heavy$tail#$il" \
        $(for s in $SEEDS; do echo $P/eval-ppo-s$s-reactive$tail $P/shift-ppo-s$s-heavy$tail; done) --out $P/robustness$tail
  done
  .venv/bin/python scripts/plot_ppo.py $P/ppo-s* --out docs/img/ppo_curves.png ;;
why)  # why PPO does not beat IL here (docs/results.md): the deterministic policies on their own K = 400 training
  # scenarios, then reward and exploration-noise pilots (seed 0, 409,600 env-steps, against ppo-s0's own curve)
  $ECD eval --store $S --split train --subset $R/subset-400.json --agents log --device cpu \
      --planners $R/il-bicycle/checkpoint,$P/ppo-s0/checkpoint,$P/pilots/w-prog50/checkpoint --out $P/diag/train-k400-log
  $ECD report $P/diag/train-k400-log --baseline il-bicycle:il-bicycle --out $P/diag/report-train-k400
  while read -r name opts; do
    [ -n "$name" ] || continue
    pilot=pilots/$name
    finished $P/$pilot && continue
    resume=$(resume_flag $P/$pilot)  # (none saved yet: starts over)
    # shellcheck disable=SC2086
    $ECD train ppo --store $S --subset $R/subset-400.json --init $R/il-bicycle/checkpoint --out $P/$pilot \
        --seed 0 --total-steps 409600 --val-every 10 --val-limit 100 --max-minutes $MAX_MINUTES --device cpu --anchor-coef 0 $resume $opts
  done <<'LIST'
w-prog50 --reward.w-progress 50
w-prog100 --reward.w-progress 100
lv-a --reward.w-progress 50 --reward.progress-form levels
lv-b --reward.w-progress 50 --reward.progress-form levels --reward.w-speed 0 --reward.w-offroad -1 --reward.w-collision -1 --reward.w-wrongway -1
std-a --init-std 0.3,0.002
std-b --init-std 0.3,0.002 --reward.w-progress 50
LIST
  .venv/bin/python scripts/plot_ppo.py $P/ppo-s0 $P/pilots/{w-prog50,w-prog100,lv-a,lv-b,std-a} --out docs/img/ppo_why.png ;;
ablation)  # each option the paper leaves open, one at a time against ecd's defaults, 300 K env-steps (seed 0);
  # the baseline is ppo-s0's own validation at 300 K steps (the same seed and stream)
  while read -r name opts; do
    [ -n "$name" ] || continue
    ab=abl-$name
    finished $P/$ab && continue
    resume=$(resume_flag $P/$ab)  # (none saved yet: starts over)
    # shellcheck disable=SC2086
    $ECD train ppo --store $S --subset $R/subset-400.json --init $R/il-bicycle/checkpoint --out $P/$ab \
        --total-steps 307200 --val-every 10 --val-limit 100 --max-minutes $MAX_MINUTES --device cpu --anchor-coef 0 $resume $opts
  done <<'LIST'
paper --beta-param alpha-beta --critic shared --lr 3e-4 --value-lr 3e-4 --ent-coef 1 --value-coef 0.01 --value-warmup 0
ent1 --ent-coef 1
offset0 --beta-offset 0
shared --critic shared
detached --critic detached
no-termination --no-end-on-collision --no-end-on-offroad
no-adv-norm --no-norm-adv
clip-value --clip-value 10
epochs2 --epochs 2
target-kl --target-kl 0.02
end-on-arrival --end-on-arrival
reactive --train-agents reactive
lr1e-4 --lr 1e-4
LIST
  ;;
*) echo "unknown step $step" >&2; exit 2 ;;
esac; done
