#!/usr/bin/env bash
# PPO throughput on one CUDA GPU (issue 12): the `paper` preset (BERT-mini) at the paper's env counts
# N = 400 and 3,150, and the `tiny` preset beside it. Run from the repository root on a machine with
# ecd installed (CUDA torch):
#   bash scripts/gpu_bench_ppo.sh            # uses data/store (ingested from the default data if absent)
#   STORE=/data/womd-store INIT=runs/il-bicycle/checkpoint bash scripts/gpu_bench_ppo.sh
# Target: >= 20,000 env-steps/s end to end on one H100 for `paper`, so the paper's 6 M env-steps take
# under 5 minutes. The rate does not depend on the weights, so INIT is optional (an untrained model).
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
STORE=${STORE:-data/store}
SPLIT=${SPLIT:-train}
INIT=${INIT:+--init $INIT}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
for agents in log reactive; do
  # shellcheck disable=SC2086
  "$ECD" bench ppo --store "$STORE" --split "$SPLIT" --device cuda --preset paper --envs 400,3150 \
      --agents $agents --iterations 4 $INIT
done
# shellcheck disable=SC2086
"$ECD" bench ppo --store "$STORE" --split "$SPLIT" --device cuda --preset tiny --envs 256,1024,3150 --agents log $INIT
