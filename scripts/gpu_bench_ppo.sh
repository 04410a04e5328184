#!/usr/bin/env bash
# PPO throughput on one CUDA GPU (issues 12 and 27): the `paper` preset (BERT-mini) and the `fast`
# preset (late-fusion encoder) at the paper's env counts N = 400 and 3,150, `tiny` beside them.
# Run from the repository root on a machine with ecd installed (CUDA torch):
#   bash scripts/gpu_bench_ppo.sh            # uses data/store (ingested from the default data if absent)
#   STORE=/data/womd-store INIT=runs/il-bicycle/checkpoint bash scripts/gpu_bench_ppo.sh
# Target (issue 27): >= 50,000 env-steps/s end to end on one H100 with `paper`, so the paper's 16 M
# env-steps take under 6 minutes. The rate does not depend on the weights, so INIT is optional (an
# untrained model of each preset; a given INIT must match the preset, so give it with PRESETS=...).
# Each row states its critic and its epochs x minibatches; CRITIC=... and EPOCHS=... override the
# presets' recipe for every row.
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
STORE=${STORE:-data/store}
SPLIT=${SPLIT:-train}
INIT=${INIT:+--init $INIT}
PRESETS=${PRESETS:-paper,fast}
EXTRA="${CRITIC:+--critic $CRITIC} ${EPOCHS:+--epochs $EPOCHS}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
for agents in log reactive; do
  # shellcheck disable=SC2086
  "$ECD" bench ppo --store "$STORE" --split "$SPLIT" --device cuda --preset "$PRESETS" --envs 400,3150 \
      --agents $agents --iterations 4 $INIT $EXTRA
done
# shellcheck disable=SC2086
[ -n "$INIT" ] || "$ECD" bench ppo --store "$STORE" --split "$SPLIT" --device cuda --preset tiny --envs 256,1024,3150 \
    --agents log $EXTRA
