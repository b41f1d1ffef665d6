#!/usr/bin/env bash
# The belief modules compared: gru (the paper's), lstm and transformer (causal attention over the
# last model.attention_window = 16 steps), BMIL on Hopper-P, 2M agent steps, seeds 0-1, every other
# setting the default. 6 runs, about 4 core-hours at the rates of docs/results/beliefs.md.
# Resumable: run it again and finished runs are skipped, the others resume from their checkpoints.
#
#   OUT=~/bmil-runs/beliefs WORKERS=1 bash docs/results/beliefs.sh
set -euo pipefail
OUT=${OUT:-$HOME/bmil-runs/beliefs}
WORKERS=${WORKERS:-1}
for b in gru lstm transformer; do
  bmil sweep --algos bmil --tasks Hopper-P --seeds 0-1 --timesteps 2000000 --workers "$WORKERS" \
    --set rollout.env_backend=envpool --set model.belief=$b --out "$OUT/$b" --resume
done
# the probe: a ridge regression from the belief to the hidden velocities, on fresh episodes
for run in "$OUT"/*/bmil/Hopper-P/seed*; do
  [ -f "$run/probe.json" ] || bmil probe "$run" --json > /dev/null
done
python -m bmil.experiments.diagnostics --markdown \
  gru="$OUT/gru/bmil/Hopper-P" lstm="$OUT/lstm/bmil/Hopper-P" transformer="$OUT/transformer/bmil/Hopper-P"
