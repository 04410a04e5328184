#!/usr/bin/env bash
# The numbers of docs/evaluation.md: the reference planners on the default data (data/store, made by
# `make run`) and on the real WOMD sample, under both protocols, and the Ego-Shifting sweep.
# Sections: bash scripts/reference_evals.sh [val] [womd] [sweep] [idm]   (a finished evaluation is skipped)
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
R=runs/reference-evals
WOMD=${WOMD:-../shared/data/womd/motion_data_one_example.tfrecord}
STEPS=${*:-val womd sweep idm}
mkdir -p $R
for step in $STEPS; do case $step in
val)  # the default validation split (80 scenarios), both agent settings, both protocols
  for p in full-episode end-at-arrival; do
    for a in log reactive; do
      $ECD eval --store data/store --split val --planners expert,constant-velocity,idm --agents $a --protocol $p \
          --out $R/val-$a-$p --device cpu
      $ECD eval --store data/store --split val --planners expert --dynamics bicycle --agents $a --protocol $p \
          --out $R/val-$a-bicycle-expert-$p --device cpu
    done
    $ECD report $R/val-log-$p $R/val-log-bicycle-expert-$p $R/val-reactive-$p $R/val-reactive-bicycle-expert-$p \
        --out $R/report-val-$p
  done ;;
womd)  # the one real scenario
  [ -f $R/womd-store/manifest.json ] || $ECD ingest "$WOMD" --out $R/womd-store --split val
  for p in full-episode end-at-arrival; do
    for a in log reactive; do
      $ECD eval --store $R/womd-store --split val --planners expert,constant-velocity --agents $a --protocol $p \
          --out $R/womd-$a-$p --device cpu
      $ECD eval --store $R/womd-store --split val --planners expert --dynamics bicycle --agents $a --protocol $p \
          --out $R/womd-$a-bicycle-expert-$p --device cpu
    done
    $ECD report $R/womd-log-$p $R/womd-log-bicycle-expert-$p $R/womd-reactive-$p $R/womd-reactive-bicycle-expert-$p \
        --out $R/report-womd-$p
  done ;;
sweep)  # the paper's grid, reactive agents, full-episode protocol (docs/img/sweep_reference.png)
  $ECD eval --store data/store --split val --planners expert,constant-velocity,idm --agents reactive --sweep \
      --out $R/sweep-reactive --device cpu
  cp $R/sweep-reactive/sweep.png docs/img/sweep_reference.png ;;
idm)  # docs/sim.md: the reactive rows with Waymax's and ecd's IDM agents, both protocols
  for p in full-episode end-at-arrival; do
    for m in waymax ecd; do
      $ECD eval --store data/store --split val --planners expert,constant-velocity,idm --agents reactive --idm $m \
          --protocol $p --out $R/idm-$m-$p --device cpu
    done
  done ;;
*) echo "unknown step $step" >&2; exit 2 ;;
esac; done
