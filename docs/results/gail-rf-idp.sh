#!/usr/bin/env bash
# Why GAIL-RF collapses on InvertedDoublePendulum-P (docs/results/gaps.md): the grid's seeds 0, 1 and 2
# all learn to about 7000 by 1M agent steps, then fall to 12-20-step episodes by 2M, their policy
# std decayed to 0.07-0.1 and the mean action of the final policy at the bound in 59-70% of steps.
# Each row changes the grid's defaults; its control is the grid's own run of the same seed. The grid's
# budget (7.5M agent steps), so the learning-rate schedule is the grid's; the collapse shows by 2M.
#
# Stage 1, the bound (seed 0):
#   raw-actions:  model.clip_actions=false. D and the belief read the raw Gaussian sample, as the
#                 2018 code did; the environment clamps what it executes, as before. D can then tell a
#                 sample beyond the bound from the expert's actions (0.08% of which reach |a| > 0.99).
#   entropy:      loss.entropy_coef=0.01 (the A2C entropy bonus of OpenAI Baselines).
# Stage 2, the 2018 behaviours GAIL-RF uses (docs/results/fidelity.md, table at the top), seed 0:
#   earlier:      all of them set back to the earlier defaults (D's gradient unclipped, detach every
#                 update, time-limit ends bootstrapped, expert streams not partitioned);
#   model-clip:   the joint clip alone set back;  no-sawtooth: the sawtooth alone set back.
# Stage 3: no-sawtooth, seed 1 (the grid's seed 1 collapsed as seed 0 did), in a folder of its own
# (a sweep locks its folder, so it can run beside stage 2).
# Stage 4: kept-graph, seeds 0 and 1: the sawtooth as the 2018 code ran it under PyTorch 0.4
#   (rollout.tbptt_graph=kept: backward through the kept graph, current weights, activations of then).
# About 0.8 core-hours per run at full length (2700 agent steps/s on one core). Resumable.
#
#   OUT=~/bmil-runs/gail-rf-idp STAGE=2 bash docs/results/gail-rf-idp.sh
#   python -m bmil.experiments.diagnostics --markdown grid=results/paper-grid-rerun/gail-rf/InvertedDoublePendulum-P \
#     $(for d in $OUT/*; do echo ${d##*/}=$d/gail-rf/InvertedDoublePendulum-P; done)   # one row per seed
#   python -m bmil.experiments.diagnostics $OUT/ROW/gail-rf/InvertedDoublePendulum-P/seed0 --windows 250000
set -euo pipefail
OUT=${OUT:-$HOME/bmil-runs/gail-rf-idp}
STAGE=${STAGE:-1}
# The rows were measured against the grid's defaults of then, the re-run sawtooth (rollout.tbptt_graph="rerun";
# the default is "kept" since 2026-12-18, which stage 4 sets again, the later --set winning).
S=(--algos gail-rf --tasks InvertedDoublePendulum-P --timesteps 7500000 --workers 1 --set rollout.env_backend=auto
   --resume --set rollout.tbptt_graph=rerun)
if [ "$STAGE" = 4 ]; then
  bmil sweep "${S[@]}" --seeds 0,1 --workers 2 --out "$OUT/kept-graph" --set rollout.tbptt_graph=kept
  exit
fi
if [ "$STAGE" = 3 ]; then
  S+=(--seeds 1)
  bmil sweep "${S[@]}" --out "$OUT/no-sawtooth-seed1" --set rollout.tbptt=sliding --set rollout.tbptt_updates=1
  exit
fi
S+=(--seeds 0)
if [ "$STAGE" = 1 ]; then
  bmil sweep "${S[@]}" --out "$OUT/raw-actions" --set model.clip_actions=false &
  bmil sweep "${S[@]}" --out "$OUT/entropy" --set loss.entropy_coef=0.01 &
else
  bmil sweep "${S[@]}" --out "$OUT/earlier" --set loss.grad_clip=model --set rollout.tbptt=sliding \
    --set rollout.tbptt_updates=1 --set loss.bootstrap_truncation=true --set rollout.expert_partition=false &
  bmil sweep "${S[@]}" --out "$OUT/model-clip" --set loss.grad_clip=model &
  bmil sweep "${S[@]}" --out "$OUT/no-sawtooth" --set rollout.tbptt=sliding --set rollout.tbptt_updates=1 &
fi
wait
