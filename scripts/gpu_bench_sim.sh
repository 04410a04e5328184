#!/usr/bin/env bash
# Simulator throughput on one CUDA GPU (issue 4): the CPU table's configurations plus the large
# batches a GPU is for. Run from the repository root on a machine with ecd installed (CUDA torch):
#   bash scripts/gpu_bench_sim.sh            # uses data/store (ingested from the default data if absent)
#   STORE=/data/womd-store SPLIT=val bash scripts/gpu_bench_sim.sh
# Targets: >= 1,000,000 object-steps/s (~8,000 scenario-steps/s with 128 slots) and B >= 8,192
# scenarios in parallel on one 80 GB card. Peak MB is torch.cuda.max_memory_allocated.
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
STORE=${STORE:-data/store}
SPLIT=${SPLIT:-train}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
"$ECD" bench sim --store "$STORE" --split "$SPLIT" --device cuda --batch 16,64,256,1024,4096,8192 \
    --agents log,reactive --slots 128
"$ECD" bench sim --store "$STORE" --split "$SPLIT" --device cuda --batch 16384 --agents reactive --slots 128
