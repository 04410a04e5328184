#!/usr/bin/env bash
# Tokeniser and IL-training throughput on one CUDA GPU (issue 6): the paper preset at the paper's
# batch (3,000 samples per step per GPU) and smaller ones, with peak memory. From the repo root:
#   bash scripts/gpu_bench_model.sh            # data/store (ingested from the default data if absent)
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
STORE=${STORE:-data/store}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
"$ECD" bench model --store "$STORE" --device cuda --batch 1024 --preset paper,tiny --train-batch 256,1024,3000
