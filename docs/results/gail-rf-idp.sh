#!/usr/bin/env bash
# Why GAIL-RF collapses on InvertedDoublePendulum-P (docs/results/gaps.md): the grid's seeds 0 and 1
# both learn to about 7000 by 1M agent steps, then fall to 15-20-step episodes by 2M, their policy
# std decayed to 0.07-0.1 and the mean action of the final policy beyond the bound in 59% of steps.
# Two changes, one at a time, against the grid's own runs of the same seeds (the control):
#   raw-actions:  model.clip_actions=false. D and the belief read the raw Gaussian sample, as the
#                 2018 code did; the environment clamps what it executes, as before. D can then tell a
#                 sample beyond the bound from the expert's actions (0.08% of which reach |a| > 0.99).
#   entropy:      loss.entropy_coef=0.01 (the A2C entropy bonus of OpenAI Baselines), which keeps the
#                 policy's std from decaying.
# The grid's budget (7.5M agent steps, so the learning-rate schedule is the grid's); the collapse shows
# by 2M. 4 runs of about 0.8 core-hours each (2700 agent steps/s on one core). Resumable.
#
#   OUT=~/bmil-runs/gail-rf-idp WORKERS=2 bash docs/results/gail-rf-idp.sh
#   python -m bmil.experiments.diagnostics --markdown grid=results/paper-grid/gail-rf/InvertedDoublePendulum-P \
#     raw-actions=$OUT/raw-actions/gail-rf/InvertedDoublePendulum-P entropy=$OUT/entropy/gail-rf/InvertedDoublePendulum-P
set -euo pipefail
OUT=${OUT:-$HOME/bmil-runs/gail-rf-idp}
WORKERS=${WORKERS:-1}
S=(--algos gail-rf --tasks InvertedDoublePendulum-P --timesteps 7500000 --workers 1 --set rollout.env_backend=auto --resume)
for seed in 0 1; do
  if [ "$WORKERS" -ge 2 ]; then
    bmil sweep "${S[@]}" --seeds $seed --out "$OUT/raw-actions" --set model.clip_actions=false &
    bmil sweep "${S[@]}" --seeds $seed --out "$OUT/entropy" --set loss.entropy_coef=0.01
    wait
  else
    bmil sweep "${S[@]}" --seeds $seed --out "$OUT/raw-actions" --set model.clip_actions=false
    bmil sweep "${S[@]}" --seeds $seed --out "$OUT/entropy" --set loss.entropy_coef=0.01
  fi
done
