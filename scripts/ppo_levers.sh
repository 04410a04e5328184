#!/usr/bin/env bash
# Issue 28, E2 and E3: each of the three suspected causes changed alone, PPO-bicycle from the fast IL-bicycle on
# K = 400 benchmark training scenarios (runs/recipe/k400.json), 1 M env-steps, validated every 10 iterations on 200
# held-out training scenarios (runs/recipe/held200.json: not in K, not the val split); 2 seeds.
#   base     ecd's defaults before E4 (bounded reward, init_std 0.5,0.005, 1 epoch, joint clipping, unscaled rewards,
#            no anchor: every arm but the anchor ones passes --anchor-coef 0, the default since E4 being 1)
#   noise    the calibrated initial spread alone (init_std 0.5,0.00075: scripts/ppo_noise.sh)
#   trust    the update alone: 4 epochs, target KL 0.01, separate clipping, return-std reward scaling
#   authors  the authors' reward alone (full-length episodes)       carl  the CaRL-style reward alone
# and, after those (docs/ppo-experiments.md "E4"):
#   anchor1  a pull towards the IL start alone (--anchor-coef 1)
#   nt       noise and trust together                                ntc   noise, trust and carl together
#   ta       trust and the anchor together                           nta   noise, trust and the anchor together
# Usage: bash scripts/ppo_levers.sh ARM [SEED...]   (MAX_MINUTES per invocation, default 40; a re-run resumes)
set -euo pipefail
source "$(dirname "$0")/runs.sh"
ECD=${ECD:-.venv/bin/ecd}
S=data/bench-store
E=runs/levers
MAX_MINUTES=${MAX_MINUTES:-40}
STEPS=${STEPS:-1000000}
arm=$1; shift
case $arm in
  base) opts=(--anchor-coef 0) ;;
  noise) opts=(--anchor-coef 0 --init-std 0.5,0.00075) ;;
  trust) opts=(--anchor-coef 0 --epochs 4 --target-kl 0.01 --grad-clip separate --reward-scaling return-std) ;;
  authors) opts=(--anchor-coef 0 --reward.form authors) ;;
  carl) opts=(--anchor-coef 0 --reward.form carl) ;;
  anchor1) opts=(--anchor-coef 1) ;;
  nt) opts=(--anchor-coef 0 --init-std 0.5,0.00075 --epochs 4 --target-kl 0.01 --grad-clip separate --reward-scaling return-std) ;;
  ta) opts=(--epochs 4 --target-kl 0.01 --grad-clip separate --reward-scaling return-std --anchor-coef 1) ;;
  nta) opts=(--init-std 0.5,0.00075 --epochs 4 --target-kl 0.01 --grad-clip separate --reward-scaling return-std
             --anchor-coef 1) ;;
  ntc) opts=(--anchor-coef 0 --init-std 0.5,0.00075 --epochs 4 --target-kl 0.01 --grad-clip separate --reward-scaling return-std
             --reward.form carl) ;;
  *) opts=($EXTRA) ;;  # any other name: the options in EXTRA (on ecd's defaults, the anchor included)
esac
mkdir -p $E
for seed in ${*:-0 1}; do
  out=$E/$arm-s$seed
  finished $out && continue
  resume=$(resume_flag $out)
  $ECD train ppo --preset fast --store $S --subset runs/recipe/k400.json --init runs/bench/il-bicycle-fast/checkpoint \
      --out $out --seed $seed --total-steps $STEPS --val-split train --val-subset runs/recipe/held200.json \
      --val-every 10 --max-minutes $MAX_MINUTES --device cpu $resume "${opts[@]}"
done
