#!/usr/bin/env bash
# run.precision=bf16 against fp32: BMIL on Hopper-P, 2M agent steps, seeds 0-1, every other setting the
# default. The fp32 runs are the beliefs study's gru runs (beliefs.sh, the same command without the
# precision); this script trains the bf16 pair and prints the table of both. About 1.5 core-hours.
# Resumable: run it again and finished runs are skipped, the others resume from their checkpoints.
#
#   OUT=~/bmil-runs/bf16 BELIEFS=~/bmil-runs/beliefs WORKERS=1 bash docs/results/bf16.sh
set -euo pipefail
OUT=${OUT:-$HOME/bmil-runs/bf16}
BELIEFS=${BELIEFS:-$HOME/bmil-runs/beliefs}
WORKERS=${WORKERS:-1}
bmil sweep --algos bmil --tasks Hopper-P --seeds 0-1 --timesteps 2000000 --workers "$WORKERS" \
  --set rollout.env_backend=envpool --set model.belief=gru --set run.precision=bf16 --out "$OUT/bf16" --resume
python -m bmil.experiments.diagnostics --markdown fp32="$BELIEFS/gru/bmil/Hopper-P" bf16="$OUT/bf16/bmil/Hopper-P"
