#!/usr/bin/env bash
# Which of the 2018 code's behaviours lets GAIL-RF's discriminator win on Hopper-P (fidelity.md: with
# the settled defaults both grid seeds collapse, 983 and 302; the earlier defaults' seed 0 ended at
# 3262.9 on the dataset before its repair). GAIL-RF, Hopper-P, the grid's budget of 7.5M agent steps.
# First the control: every behaviour GAIL-RF uses set back to its earlier value, seeds 0 and 1 (if
# these fall too, no behaviour is to blame). Then seed 0 with the settled defaults and one behaviour
# set back at a time. 6 runs of about 1 core-hour each (2100-2200 agent steps/s on one core).
# It trains on the shipped datasets, which hold the experts' sampled actions (docs/experts.md, "Shipped
# datasets"); the collapses above were on mean-action data (results/paper-grid-mean-actions/), so run it
# only if the grid's GAIL-RF runs on the new data collapse too, and compare with those (settled= below).
# Resumable: run it again and finished runs are skipped, the others resume from their checkpoints.
#
#   OUT=~/bmil-runs/gail-rf-defaults WORKERS=1 bash docs/results/gail-rf-defaults.sh
#   python -m bmil.experiments.diagnostics --markdown $(for d in $OUT/*; do echo ${d##*/}=$d/gail-rf/Hopper-P; done) \
#     settled=~/bmil-runs/paper-grid/gail-rf/Hopper-P
set -euo pipefail
OUT=${OUT:-$HOME/bmil-runs/gail-rf-defaults}
WORKERS=${WORKERS:-1}
S=(--algos gail-rf --tasks Hopper-P --timesteps 7500000 --workers "$WORKERS" --set rollout.env_backend=envpool --resume)
# what GAIL-RF uses of the settled defaults (it has no regularizers and no L^IM, so the others are idle)
bmil sweep "${S[@]}" --seeds 0-1 --out "$OUT/earlier" --set loss.grad_clip=model --set rollout.tbptt=sliding \
  --set rollout.tbptt_updates=1 --set loss.bootstrap_truncation=true --set rollout.expert_partition=false
bmil sweep "${S[@]}" --seeds 0 --out "$OUT/model-clip" --set loss.grad_clip=model
bmil sweep "${S[@]}" --seeds 0 --out "$OUT/no-sawtooth" --set rollout.tbptt=sliding --set rollout.tbptt_updates=1
bmil sweep "${S[@]}" --seeds 0 --out "$OUT/bootstrap" --set loss.bootstrap_truncation=true
bmil sweep "${S[@]}" --seeds 0 --out "$OUT/no-partition" --set rollout.expert_partition=false
