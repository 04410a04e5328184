#!/usr/bin/env bash
# Carry stopped training runs from one session to the next through git: runs/ is ignored, and a new checkout does
# not have it. `save` copies each RUN's resumable state (config.json, the logs, checkpoint/ with the trainer state,
# best/) to results/wip/RUN; `restore` copies it back, so `--resume` continues the run bit for bit.
# Usage: bash scripts/carry_runs.sh save|restore RUN...   e.g.  bash scripts/carry_runs.sh save runs/recipe/fast/ppo-s0
# A finished run's rows are collected with scripts/collect_results.sh instead; `drop RUN...` removes its wip copy.
set -euo pipefail
action=$1; shift
for run in "$@"; do
  run=${run%/}
  wip=results/wip/${run#runs/}
  case $action in
  save)
    [ -f "$run/checkpoint/trainer.pt" ] || { echo "$run: no checkpoint/trainer.pt to carry" >&2; exit 2; }
    rm -rf "$wip.tmp"; mkdir -p "$wip.tmp"
    for f in config.json iterations.csv validation.csv curves.png checkpoint best; do
      [ -e "$run/$f" ] && cp -r "$run/$f" "$wip.tmp/"
    done
    rm -rf "$wip"; mv "$wip.tmp" "$wip"
    echo "saved $run -> $wip ($(du -sh "$wip" | cut -f1))" ;;
  restore)
    [ -d "$wip" ] || { echo "$wip: nothing saved for $run" >&2; exit 2; }
    [ -e "$run" ] && { echo "$run exists: not overwritten (remove it first)" >&2; exit 2; }
    mkdir -p "$(dirname "$run")"; cp -r "$wip" "$run"
    echo "restored $wip -> $run" ;;
  drop) rm -rf "$wip"; echo "dropped $wip" ;;
  *) echo "action must be save, restore or drop" >&2; exit 2 ;;
  esac
done
