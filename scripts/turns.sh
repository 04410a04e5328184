#!/usr/bin/env bash
# Issue 39's lever runs on the synthetic benchmark (data/bench-store, as scripts/il_synthetic.sh
# makes it), CPU: IL with the fast recipe (batch 128, lr 5e-4 cosine, 10 epochs) per arm and seed,
# then each checkpoint's evaluation on the 200 validation scenarios, log replay and reactive agents.
#   bash scripts/turns.sh ARM SEED [DYNAMICS] [PRESET]
# Arms (one lever at a time, then the combination):
#   base       the paper's layout, the log's rows alone (today's IL)
#   long       the same for 30 epochs (the optimiser steps of the replay arms: the control)
#   corr       + 2 corrective replays per scenario (ecd tokenise --replays.count 2, pipeline/tokens/shards.py)
#   path       the path layout (model/tokens.py), the log's rows alone
#   path-corr  the path layout + 2 corrective replays
#   path-stop  path-corr whose replays' clock runs 0-2 s ahead and whose tracker brakes to a stand at
#              the route's end (ecd tokenise --replays.lead-max 20 --replays.stop-decel 4): the after-arrival lever
#   corr-stop  the same replays under the paper's layout
#   path-stop-lead4  path-stop whose replays' clock runs 0-4 s ahead (--replays.lead-max 40): more states past the end
#   path-stop-dagger path-stop + 2 replays per scenario driven by the bicycle path-stop checkpoint of the same
#              preset and seed (DAgger, --replays.driven 2 --replays.driver ...), labelled by the tracker
#   path-stop-dagger-ahead  path-stop-dagger whose tracker brakes before the end so as to stand at it
#              (--replays.stop-ahead), not from the end on
#   path-stop-ahead  path-stop with --replays.stop-ahead (the same lever without the DAgger replays)
# EPOCHS=N overrides the epochs; the run's name then ends in -eN (e.g. path-stop with EPOCHS=3: about
# base's optimiser steps, the quickstart's recipe). A finished run is skipped, a stopped one resumes;
# runs/turns/ARM-DYN-PRESET-sSEED[-eN], evals beside it.
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
S=data/bench-store
R=runs/turns
arm=$1 seed=$2 dyn=${3:-bicycle} preset=${4:-fast}
epochs=${EPOCHS:-10} layout=paper replays=0 extra=
case $arm in
base) ;;
long) epochs=${EPOCHS:-30} ;;
corr) replays=2 ;;
path) layout=path ;;
path-corr) layout=path replays=2 ;;
path-stop) layout=path replays=2 extra="--replays.lead-max 20 --replays.stop-decel 4" ;;
corr-stop) replays=2 extra="--replays.lead-max 20 --replays.stop-decel 4" ;;
path-stop-lead4) layout=path replays=2 extra="--replays.lead-max 40 --replays.stop-decel 4" ;;
path-stop-ahead) layout=path replays=2 extra="--replays.lead-max 20 --replays.stop-decel 4 --replays.stop-ahead" ;;
path-stop-dagger) layout=path replays=2
  extra="--replays.lead-max 20 --replays.stop-decel 4 --replays.driven 2 --replays.driver $R/path-stop-bicycle-$preset-s$seed/checkpoint" ;;
path-stop-dagger-ahead) layout=path replays=2
  extra="--replays.lead-max 20 --replays.stop-decel 4 --replays.stop-ahead --replays.driven 2 --replays.driver $R/path-stop-bicycle-$preset-s$seed/checkpoint" ;;
*) echo "unknown arm $arm" >&2; exit 2 ;;
esac
run=$R/$arm-$dyn-$preset-s$seed${EPOCHS:+-e$EPOCHS}
mkdir -p $R
tokens=
if [ -n "$extra" ]; then  # replays beyond train il's own --replays.count N: tokenised here
  tokens=$S/tokens/train-$dyn-$arm
  case $arm in *dagger*) tokens=$tokens-$preset-s$seed ;; esac  # its driver is the seed's own checkpoint
  [ -f $tokens/manifest.json ] || $ECD tokenise --store $S --split train --dynamics $dyn --layout $layout \
    --replays.count $replays $extra --out $tokens
  tokens="--tokens $tokens"
fi
if [ ! -f $run/summary.json ]; then
  resume=; [ -f $run/config.json ] && resume=--resume
  $ECD train il --dynamics $dyn --store $S --preset $preset --batch-size 128 --lr 5e-4 --lr-schedule cosine \
    --epochs $epochs --val-every 0 --seed $seed --layout $layout --replays.count $replays $tokens --out $run \
    --device cpu $resume
fi
for a in log reactive; do
  [ -f $run-eval-$a/summary.json ] || $ECD eval --store $S --split val --device cpu --planners $run/checkpoint \
    --agents $a --out $run-eval-$a
done
