#!/usr/bin/env bash
# Why GAIL-RF climbs faster than BMIL on Humanoid-P (docs/results/gaps.md, Humanoid-P). BMIL differs from
# GAIL-RF in two parts: its D reads the belief (and trains it), and its belief carries the forward, inverse
# and action regularizers with their replay. The bmil-noreg preset keeps the first and drops the second
# (bmil/algos/presets.py), so it tells the two apart: it differs from GAIL-RF in model.disc_reads_belief
# alone. D reading the belief is itself two parts: D's input, and L^IM (D's loss through the frozen D,
# loss.imitation_coef) training the belief; ROW=no-lim sets loss.imitation_coef=0 to tell those apart.
# ROW=no-act keeps both and takes the previous actions out of the belief's input
# (model.belief_reads_actions=false): does D tell agent from expert by the belief's record of the actions?
# Seeds 0 and 1 as one population, on the grid's schedule (7.5M agent steps, so the learning rate decays
# as in the grid's runs), stopped at 2.5M agent steps, where the grid's BMIL and GAIL-RF runs are already
# apart (1.5-2.5M). About 1 hour per row on one core beside another run. Resumable: run it
# again and it goes on from its checkpoints.
#
#   bash docs/results/humanoid-noreg.sh                      # ROW=noreg: train, stop at 2.5M
#   ROW=no-lim bash docs/results/humanoid-noreg.sh           # the same with loss.imitation_coef=0
#   ROW=no-act bash docs/results/humanoid-noreg.sh           # the same with model.belief_reads_actions=false
#   STAGE=publish bash docs/results/humanoid-noreg.sh        # (with ROW=...) config, metrics, plot
#   python -m bmil.experiments.diagnostics results/diagnostics/humanoid-p-noreg/seed0 --windows 500000 --to 2500000
#   python -m bmil.experiments.diagnostics --markdown bmil-noreg=results/diagnostics/humanoid-p-noreg \
#     bmil-noreg-no-lim=results/diagnostics/humanoid-p-noreg-no-lim \
#     bmil-noreg-no-act=results/diagnostics/humanoid-p-noreg-no-act \
#     bmil=results/paper-grid/bmil/Humanoid-P gail-rf=results/paper-grid/gail-rf/Humanoid-P \
#     --to 2500000 --plot docs/results/humanoid-noreg.png
set -euo pipefail
ROW=${ROW:-noreg}
case "$ROW" in
  noreg) EXTRA=(); SUFFIX= ;;
  no-lim) EXTRA=(--set loss.imitation_coef=0); SUFFIX=-no-lim ;;
  no-act) EXTRA=(--set model.belief_reads_actions=false); SUFFIX=-no-act ;;
  *) echo "ROW=$ROW: expected noreg, no-lim or no-act" >&2; exit 2 ;;
esac
OUT=${OUT:-$HOME/bmil-runs/diag/bmil-noreg-hum$SUFFIX}
STOP=${STOP:-2500000}
DEST=${DEST:-results/diagnostics/humanoid-p-noreg$SUFFIX}
SEEDS=(0 1)

if [ "${STAGE:-train}" = publish ]; then
  # A stopped run has no summary.json, so `bmil publish` refuses it: its config (seed, commit, demos'
  # sha256) and gzipped metrics are what the windows and the figure read.
  for s in "${SEEDS[@]}"; do
    mkdir -p "$DEST/seed$s"
    cp "$OUT/seed$s/config.json" "$DEST/seed$s/"
    gzip -9n < "$OUT/seed$s/metrics.csv" > "$DEST/seed$s/metrics.csv.gz"
    python -c "import sys; from bmil.experiments.plots import plot_run; plot_run(sys.argv[1], dpi=45)" "$DEST/seed$s"
  done
  exit
fi

last_step() { tail -n 1 "$OUT/seed$1/metrics.csv" 2>/dev/null | cut -d, -f2; }
past_stop() {
  for s in "${SEEDS[@]}"; do
    n=$(last_step "$s")
    [[ "$n" =~ ^[0-9]+$ ]] && [ "$n" -ge "$STOP" ] || return 1
  done
}

if past_stop; then echo "both seeds are past $STOP agent steps in $OUT"; exit 0; fi
bmil train --algo bmil-noreg --task Humanoid-P --seeds 0-1 --timesteps 7500000 --set rollout.env_backend=auto \
  --threads 1 --no-progress --out "$OUT" --resume ${EXTRA[@]+"${EXTRA[@]}"} &
pid=$!
trap 'kill -TERM "$pid" 2>/dev/null' TERM INT  # stopping the script stops the training, with a checkpoint
while kill -0 "$pid" 2>/dev/null; do
  # SIGTERM: the trainer writes a checkpoint and exits
  if past_stop; then kill -TERM "$pid"; break; fi
  sleep 60
done
wait "$pid"  # the trainer's own exit status: 0 when stopped by SIGTERM, 2 with its error otherwise
