#!/usr/bin/env bash
# Is the Ant-P gap the expert's? (docs/results/gaps.md, Ant-P.) BMIL reaches 0.40 of our Ant expert (the mean
# of seeds 0-2; its demonstrations score 3344) against the paper's 0.76 of an expert at 2400. This trains SAC
# on Ant with the shipped expert's recipe (`bmil expert train Ant`, seed 0 as the shipped one's) and stops it
# at the first 10k-step evaluation that reaches 2400 and whose policy then passes the stop checks: 20
# episodes on the table's seeds and the 50 on the demonstrations' seeds reach 2400 (--target 2400,
# stop_margin 0). So the expert is at least 2400, perhaps well above; the script refuses one that never
# passed. It records 50 demonstrations from it (sampled actions, as the shipped data) and trains BMIL on
# Ant-P with them: seed 0, the grid's 7.5M agent steps and settings. Compare with the grid's BMIL Ant-P
# seed 0 (1450 by the paper's metric, 0.43 of 3344).
# Cost on a 2-core machine: the shipped expert's run first passed on the table's seeds at 751k steps, at
# 42-60 steps/s (docs/experts.md), so 2-5 hours of SAC (the whole 1M budget: up to 6.6); then about 3 hours
# of BMIL (the grid's Ant-P runs took 2.7-3.2). Each stage is resumable and skipped once done: run the script
# again. To try it with SAC_STEPS and STEPS (shorter budgets), set EXPERT and RUNS to other folders: a
# finished trial would stand for the real run.
#
#   bash docs/results/ant-expert.sh                  # expert, demonstrations, BMIL
#   STAGE=publish bash docs/results/ant-expert.sh    # from the repository's root: -> results/diagnostics/ant-p-expert-2400/
#   bmil demos record Ant --policy results/diagnostics/ant-p-expert-2400/expert --episodes 50 --out Ant-2400.npz
#   python -m bmil.experiments.diagnostics results/diagnostics/ant-p-expert-2400/bmil/Ant-P/seed0 --windows 500000
set -euo pipefail
EXPERT_SET=${EXPERT:-}; RUNS_SET=${RUNS:-}
EXPERT=${EXPERT:-$HOME/bmil-runs/ant-expert-2400}
RUNS=${RUNS:-$HOME/bmil-runs/diag/ant-p-expert-2400}
DEST=${DEST:-results/diagnostics/ant-p-expert-2400}
DEMOS=$RUNS/Ant-2400.npz

if [ "${STAGE:-train}" = publish ]; then
  # the expert's evaluation and weights (an expert folder `bmil demos record --policy` reads), not the
  # dataset: it is 6.5 MB and recorded again from them by the command above (the run holds its sha256)
  mkdir -p "$DEST/expert"
  [ -f "$RUNS/runs/bmil/Ant-P/seed0/summary.json" ] || { echo "the BMIL run has not finished" >&2; exit 2; }
  cp "$EXPERT/expert.json" "$EXPERT/best_policy.pt" "$DEST/expert/"
  bmil demos info Ant --path "$DEMOS" --json > "$DEST/expert/demos-info.json"
  bmil publish "$RUNS/runs" --results "$DEST"
  exit
fi

TRIAL=${SAC_STEPS:-}${STEPS:-}
if [ -n "$TRIAL" ] && { [ -z "$EXPERT_SET" ] || [ -z "$RUNS_SET" ]; }; then
  echo "SAC_STEPS or STEPS is a trial: set EXPERT and RUNS to other folders than the real run's" >&2; exit 2
fi
SAC_STEPS=${SAC_STEPS:-1000000}
[ -f "$EXPERT/expert.json" ] || bmil expert train Ant --seed 0 --target 2400 --set stop_margin=0 \
  --timesteps "$SAC_STEPS" --out "$EXPERT" --resume
# expert.json is written at the budget's end too, holding the best policy whether or not it passed
[ -n "$TRIAL" ] || python3 - "$EXPERT/expert.json" "$SAC_STEPS" <<'PY'
import json, sys
e = json.load(open(sys.argv[1]))
if e["train_steps"] >= int(sys.argv[2]) or e["return_mean"] < 2400:
    sys.exit(f"the expert never passed the stop checks ({e['return_mean']:.0f} on 20 episodes at "
             f"{e['train_steps']} steps): no demonstrations recorded")
if e["return_mean"] > 2700:  # Ant's return jumps between checks: the shipped expert stopped at 3318
    print(f"warning: this expert scores {e['return_mean']:.0f}, well above 2400; the runs below then "
          "ask less of a weaker expert than intended", file=sys.stderr)
PY
mkdir -p "$RUNS"
[ -f "$DEMOS" ] || bmil demos record Ant --policy "$EXPERT" --episodes 50 --stochastic --out "$DEMOS"
bmil demos info Ant --path "$DEMOS"
bmil sweep --algos bmil --tasks Ant-P --seeds 0 --timesteps "${STEPS:-7500000}" --workers 1 --set rollout.env_backend=auto \
  --demos "$DEMOS" --out "$RUNS/runs" --resume
