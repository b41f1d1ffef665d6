#!/usr/bin/env bash
# The reproduction of the paper's Tables 1 and 2: five methods on the six -P tasks, seeds 0-2,
# 10M paper timesteps (7.5M agent steps) each, the default (paper) configuration. 90 runs, in the
# order of paper-grid.plan, as one sweep: every worker stays busy until the grid's last run.
# Resumable: run it again and finished runs are skipped, the others resume from their checkpoints.
#
#   OUT=~/bmil-runs/paper-grid WORKERS=2 bash docs/results/paper-grid.sh
#
# Where it stands (reads the run folders only; safe while it runs):
#   bmil sweep --plan docs/results/paper-grid.plan --timesteps 7500000 --out $OUT --status
# Publish the runs finished since the last time (compact: summary, config, gzipped metrics, acting
# networks; the unfinished ones are named and left):
#   bmil publish $OUT --results results/paper-grid
# Then the tables, from what is committed:
#   bmil report results/paper-grid --out docs/results --paper-tables
set -euo pipefail
OUT=${OUT:-$HOME/bmil-runs/paper-grid}
WORKERS=${WORKERS:-1}
# The datasets are the shipped ones: the experts' sampled actions (docs/experts.md, "Shipped
# datasets"; the earlier grid on mean actions is in results/paper-grid-mean-actions/).
# The recurrent runs use the default sawtooth with the kept graph (rollout.tbptt_graph="kept", since
# 2026-12-18; docs/method.md). The 7 runs published before, with the re-run sawtooth, are in
# results/paper-grid-rerun/; the tables leave them out.
# On a machine whose $OUT lacks the published runs, copy them in first so the sweep skips them:
#   mkdir -p $OUT && cp -r results/paper-grid/* $OUT/
# The checkpoints of unfinished runs live only in $OUT: on a new machine those runs start over.
# PLAN=FILE runs the same grid in another order (a plan file's run named twice runs where it is
# first named), e.g. short runs first when the machine may not be kept until a long one ends.
PLAN=${PLAN:-$(dirname "$0")/paper-grid.plan}
bmil sweep --plan "$PLAN" --timesteps 7500000 --set rollout.env_backend=auto \
  --workers "$WORKERS" --out "$OUT" --resume
