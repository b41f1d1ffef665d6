#!/usr/bin/env bash
# Does the discriminator read the policy's noise? The shipped demonstrations held each expert's mean
# action until this study (they hold its samples since; docs/experts.md); the agent acts with Gaussian samples. `python tools/d_action_cue.py RUN` finds D's P(expert)
# on the agent's own states as high as on the expert's when the agent acts with its mean action, and
# far lower with its samples. This records demonstrations with the expert's sampled actions
# (`bmil demos record TASK --stochastic`) and trains BMIL on them: Hopper-P and
# InvertedDoublePendulum-P, seed 0, 2M agent steps, every other setting the default. Compare with
# the same runs on the then shipped (mean-action) data: the beliefs study's gru run for Hopper-P, the
# grid's InvertedDoublePendulum-P run. 2 runs of about 35 minutes on one core, plus 4 minutes of
# recording. Resumable.
#
#   OUT=~/bmil-runs/stochastic-demos [SEEDS=0-1] bash docs/results/stochastic-demos.sh
#
# ALGOS=gail-rf TASKS=Hopper STEPS=7500000 SEEDS=0-1 asks whether GAIL-RF's collapse on Hopper-P
# (fidelity.md) goes with the cue (runs/gail-rf/..., beside BMIL's runs/bmil/...).
set -euo pipefail
OUT=${OUT:-$HOME/bmil-runs/stochastic-demos}
mkdir -p "$OUT/demos"
for task in ${TASKS:-Hopper InvertedDoublePendulum}; do
  [ -f "$OUT/demos/$task.npz" ] || bmil demos record $task --episodes 50 --stochastic --out "$OUT/demos/$task.npz"
  bmil sweep --algos "${ALGOS:-bmil}" --tasks $task-P --seeds "${SEEDS:-0}" --timesteps "${STEPS:-2000000}" --workers 1 \
    --set rollout.env_backend=envpool --demos "$OUT/demos/$task.npz" --out "$OUT/runs" --resume
done
for run in "$OUT"/runs/*/*/seed*; do
  python -m bmil.experiments.diagnostics "$run" --windows 250000
  python tools/d_action_cue.py "$run" --episodes 3
done
