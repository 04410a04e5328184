#!/usr/bin/env bash
# Carry stopped training runs from one session to the next through git: runs/ is ignored, and a new checkout does
# not have it. `save` copies each RUN's resumable state (config.json, the logs, checkpoint/ with the trainer state,
# best/) to results/wip/RUN; `restore` copies it back, so `--resume` continues the run bit for bit.
# Usage: bash scripts/carry_runs.sh save|restore RUN...   e.g.  bash scripts/carry_runs.sh save runs/recipe/fast/ppo-s0
# A finished run's rows are collected with scripts/collect_results.sh instead; `drop RUN...` removes its wip copy.
# A run's fingerprint covers its store's manifest, which records the commit whose code ingested it: on a new
# checkout, rebuild the store with that commit's code (`git worktree add /tmp/c COMMIT`, then
# `PYTHONPATH=/tmp/c .venv/bin/ecd synth ...` and `... ingest ...`) for `--resume` to accept it; `save` writes the
# commit beside the run (results/wip/RUN.store-commit).
set -euo pipefail
action=$1; shift
for run in "$@"; do
  run=${run%/}
  wip=results/wip/${run#runs/}
  case $action in
  save)
    [ -f "$run/checkpoint/trainer.pt" ] || { echo "$run: no checkpoint/trainer.pt to carry" >&2; exit 2; }
    rm -rf "$wip.tmp"; mkdir -p "$wip.tmp"
    for f in config.json iterations.csv losses.csv validation.csv curves.png checkpoint best; do  # PPO and IL logs
      [ -e "$run/$f" ] && cp -r "$run/$f" "$wip.tmp/"
    done
    rm -rf "$wip"; mv "$wip.tmp" "$wip"
    store=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1])).get("store", ""))' "$run/config.json")
    [ -f "$store/manifest.json" ] && python3 -c 'import json,sys; m=json.load(open(sys.argv[1]))
print(sorted({s["code_version"]["git_commit"] for s in m["splits"].values()}))' "$store/manifest.json" > "$wip.store-commit"
    echo "saved $run -> $wip ($(du -sh "$wip" | cut -f1))" ;;
  restore)
    [ -d "$wip" ] || { echo "$wip: nothing saved for $run" >&2; exit 2; }
    [ -e "$run" ] && { echo "$run exists: not overwritten (remove it first)" >&2; exit 2; }
    mkdir -p "$(dirname "$run")"; cp -r "$wip" "$run"
    echo "restored $wip -> $run" ;;
  drop) rm -rf "$wip" "$wip.store-commit"; echo "dropped $wip" ;;
  *) echo "action must be save, restore or drop" >&2; exit 2 ;;
  esac
done
