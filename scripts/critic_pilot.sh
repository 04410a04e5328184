#!/usr/bin/env bash
# The pilot behind PPO's default critic per preset (issue 27, docs/ppo.md "Which critic"): from one
# IL-bicycle checkpoint per preset on the default store (8 epochs), PPO with each critic, 2 seeds,
# 40 iterations of 256 envs x 20 steps (204,800 env-steps; the value alone for the first 20),
# validated every 10 iterations on the 80 validation scenarios (log replay, full episode).
#   tiny: separate (a copy of the IL encoder), detached (the value head on the policy's latent, no
#         gradient into it), small (a fresh late-fusion encoder of its own)
#   fast: separate (a copy of the IL late-fusion encoder), small (a fresh one of the same shape)
# What it compares: the policy's validation AR against its start, the critic's explained
# variance, the rates (docs/ppo.md). A stopped run resumes when the script runs again.
set -euo pipefail
ECD=${ECD:-.venv/bin/ecd}
S=${STORE:-data/store}
R=${OUT:-runs/critic-pilot}
mkdir -p $R
[ -f $S/manifest.json ] || $ECD ingest --out $S
il() {  # il OUT PRESET
  [ -f $R/$1/summary.json ] || $ECD train il --dynamics bicycle --store $S --preset $2 --batch-size 128 --lr 5e-4 \
      --lr-schedule cosine --epochs 8 --val-every 0 --out $R/$1 --device cpu
}
ppo() {  # ppo PRESET INIT CRITIC SEED
  local out=$R/ppo-$1-$3-s$4
  [ "$1" = tiny ] && out=$R/ppo-$3-s$4  # the first runs' names
  local resume=; [ -f $out/config.json ] && resume=--resume  # a stopped run continues
  [ -f $out/summary.json ] || $ECD train ppo --init $R/$2/checkpoint --store $S --preset $1 --critic $3 \
      --seed $4 --num-envs 256 --rollout-steps 20 --total-steps 204800 --value-warmup 20 --val-every 10 \
      --anchor-coef 0 --out $out --device cpu $resume  # (the pilot predates the anchor default)
}
# PRESETS="fast" runs one preset; SEEDS="0" one seed
for preset in ${PRESETS:-tiny fast}; do
  if [ $preset = tiny ]; then init=il critics="separate detached small"; else init=il-fast critics="separate small"; fi
  il $init $preset
  for seed in ${SEEDS:-0 1}; do for critic in $critics; do ppo $preset $init $critic $seed; done; done
done
