#!/usr/bin/env bash
# Issue 40: PPO past its anchor, from issue 39's best IL. Everything on the benchmark store (data/bench-store, as
# scripts/il_synthetic.sh makes it), CPU, one torch thread per job, resumable (a finished step is skipped).
#   bash scripts/ppo_anchor.sh STEP [ARM]      SEEDS (default "0 1"), STEPS (PPO env-steps, default 2 M),
#                                              MAX_MINUTES (per PPO run and invocation, default 40)
# Steps:
#   start     runs/anchor/{held200,k400}.json from results/ppo-levers (disjoint), and pool1400.json: the 1,400
#             training scenarios outside held200 (ecd sample --method random --k 1400 --exclude held200)
#   il        per seed, issue 39's two-round IL-bicycle (`fast`) on pool1400 alone, so that held200 is held out
#             from IL as well as from PPO: round 1 `path-stop` (path layout, 2 tracker replays 0-2 s ahead that
#             stand at the route's end, 10 epochs) -> runs/anchor/il1-sS; round 2 the same tokens plus 2 replays
#             driven by round 1's checkpoint, the tracker braking so as to stand at the end (6 epochs) -> il-sS
#             CLOCK=1 (il, il-eval): the same in the path-clock layout (the time left and the pace it needs in the
#             ego token) -> runs/anchor/il1c-sS, ilc-sS
#   il-eval   each round-2 IL on the 200 validation scenarios (log, reactive) and on held200 (log); the expert
#             (the log replayed) on the validation scenarios, both settings
#   il-report CLOCK=1 ilc-sS paired against il-sS (runs/anchor/report-ilc-vs-il-sS-AGENTS.md)
#   ppo ARM   PPO-bicycle from il-sS (ilc-sS for clock-*) on k400 (or the arm's K), validated on held200 every 25
#             iterations; scripts/configs/anchor/ARM.toml holds the arm's options on top of common.toml (what every
#             arm shares) -> runs/anchor/ARM-sS
#   eval ARM  each seed's ARM-sS/best on the validation scenarios, both agent settings
#   shift ARM HEAVY Ego-Shifting (5 m, 20 deg, reactive) of each seed's IL start and ARM-sS/best
#   report ARM paired reports against the IL start (runs/anchor/report-ARM-sS-AGENTS.md) and robustness-ARM-sS.md
set -euo pipefail
source "$(dirname "$0")/runs.sh"
ECD=${ECD:-.venv/bin/ecd}
S=data/bench-store
R=runs/anchor
SEEDS=${SEEDS:-0 1}
STEPS=${STEPS:-2000000}
MAX_MINUTES=${MAX_MINUTES:-40}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
mkdir -p $R
step=$1 arm=${2:-}
start=il  # the IL start of ARM: il-sS, or ilc-sS (CLOCK=1 il, the path-clock layout) for the clock-* arms
[[ $arm == clock-* ]] && start=ilc
layout=path c=  # CLOCK=1: the path-clock layout, its tokens and IL runs suffixed -clock and c
[ "${CLOCK:-0}" = 1 ] && layout=path-clock c=c
C=scripts/configs/anchor  # the runs' configurations: il.toml; common.toml with ARM.toml on top (ppo ARM)
il_train() {  # il_train TOKENS EPOCHS SEED OUT
  finished $4 || $ECD train il --config $C/il.toml --epochs $2 --seed $3 --layout $layout --tokens $1 --out $4 \
    --device cpu $(resume_flag $4)
}
ev() {  # ev OUT [eval options...]
  local out=$1; shift
  [ -f $out/summary.json ] || $ECD eval --store $S --device cpu "$@" --out $out >/dev/null
}
case $step in
start)
  for m in held200 k400; do [ -f $R/$m.json ] || cp results/ppo-levers/$m.json $R/; done
  [ -f $R/pool1400.json ] || $ECD sample --method random --k 1400 --store $S --split train --seed 0 \
    --exclude $R/held200.json --out $R/pool1400.json ;;
il)
  t1=$S/tokens/train-bicycle-pool1400-path-stop${c:+-clock}
  [ -f $t1/manifest.json ] || $ECD tokenise --store $S --split train --subset $R/pool1400.json --dynamics bicycle \
    --layout $layout --replays.count 2 --replays.lead-max 20 --replays.stop-decel 4 --out $t1
  for s in $SEEDS; do
    il_train $t1 10 $s $R/il1$c-s$s
    t2=$S/tokens/train-bicycle-pool1400-dagger-ahead${c:+-clock}-s$s
    [ -f $t2/manifest.json ] || $ECD tokenise --store $S --split train --subset $R/pool1400.json \
      --dynamics bicycle --layout $layout --replays.count 2 --replays.lead-max 20 --replays.stop-decel 4 --replays.stop-ahead \
      --replays.driven 2 --replays.driver $R/il1$c-s$s/checkpoint --out $t2
    il_train $t2 6 $s $R/il$c-s$s
  done ;;
il-eval)
  for s in $SEEDS; do
    for a in log reactive; do ev $R/il$c-s$s-eval-$a --split val --planners $R/il$c-s$s/checkpoint --agents $a; done
    ev $R/il$c-s$s-held --split train --subset $R/held200.json --planners $R/il$c-s$s/checkpoint --agents log
  done
  for a in log reactive; do ev $R/expert-eval-$a --split val --planners expert --agents $a; done ;;
il-report)
  for s in $SEEDS; do
    for a in log reactive; do
      $ECD report $R/il-s$s-eval-$a $R/ilc-s$s-eval-$a --baseline il-bicycle:il-s$s --out $R/report-ilc-vs-il-s$s-$a
    done
  done ;;
ppo)  # ARM's options: scripts/configs/anchor/ARM.toml on top of common.toml (tests/test_config_cli.py checks that
  # they give the configurations of the committed runs in results/anchor)
  [ -f $C/$arm.toml ] && [ $arm != common ] && [ $arm != il ] || { echo "unknown arm $arm" >&2; exit 2; }
  for s in $SEEDS; do
    k=k400  # the K training scenarios
    [ $arm = noanchor-levels-k1400 ] && k=pool1400  # K = all 1,400
    opts=()
    [ $arm = bc ] && opts=(--bc-tokens $S/tokens/train-bicycle-pool1400-dagger-ahead-s$s)  # IL round 2's rows of K
    out=$R/$arm-s$s
    finished $out && continue
    $ECD train ppo --config $C/common.toml --config $C/$arm.toml --subset $R/$k.json --init $R/$start-s$s/checkpoint \
      --seed $s --total-steps $STEPS --max-minutes $MAX_MINUTES --out $out --device cpu $(resume_flag $out) "${opts[@]}"
  done ;;
eval)
  for s in $SEEDS; do
    for a in log reactive; do ev $R/$arm-s$s-eval-$a --split val --planners $R/$arm-s$s/best --agents $a; done
  done ;;
shift)  # HEAVY Ego-Shifting (5 m, 20 deg; reactive agents) of the IL start and of each seed's ARM-sS/best
  for s in $SEEDS; do
    ev $R/$start-s$s-shift-heavy --split val --planners $R/$start-s$s/checkpoint --agents reactive --shift both \
      --max-xy 5 --max-yaw-deg 20
    ev $R/$arm-s$s-shift-heavy --split val --planners $R/$arm-s$s/best --agents reactive --shift both --max-xy 5 \
      --max-yaw-deg 20
  done ;;
report)  # per seed: ARM-sS/best paired against its IL start in each agent setting, and the HEAVY robustness comparison
  for s in $SEEDS; do
    for a in log reactive; do
      $ECD report $R/$start-s$s-eval-$a $R/$arm-s$s-eval-$a --baseline il-bicycle:$start-s$s --out $R/report-$arm-s$s-$a
    done
    [ -f $R/$arm-s$s-shift-heavy/summary.json ] || continue  # no HEAVY run of this arm (`shift ARM`)
    $ECD report --mode robustness $R/$start-s$s-eval-reactive $R/$start-s$s-shift-heavy $R/$arm-s$s-eval-reactive \
      $R/$arm-s$s-shift-heavy --out $R/robustness-$arm-s$s
  done ;;
*) echo "unknown step $step" >&2; exit 2 ;;
esac
