#!/usr/bin/env bash
# What the Humanoid-P and Ant-P returns are paid for (docs/results/gaps.md, the section of that name).
# Each published BMIL and GAIL-RF grid run of seeds 0-2 (`bmil eval RUN --deterministic`) and the
# shipped expert on the full observation (`bmil expert eval`), 10 deterministic episodes each on reset
# seeds 20000-20009, with the return split into Gymnasium's reward_* terms. One Markdown table per task:
# a row per run, then each method's mean over its seeds, with the share of the return that is survival
# pay and the forward pay per healthy step (survive / the task's pay per healthy step). About 5 minutes
# on one core for the two tasks.
#
#   bash docs/results/reward-terms.sh                 # Humanoid and Ant
#   TASKS="Hopper Walker2d" bash docs/results/reward-terms.sh
set -euo pipefail
BMIL=${BMIL:-.venv/bin/bmil}
PY=${PY:-.venv/bin/python}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
for task in ${TASKS:-Humanoid Ant}; do
  for algo in bmil gail-rf; do
    for seed in 0 1 2; do
      "$BMIL" eval "results/paper-grid/$algo/$task-P/seed$seed" --episodes 10 --seed 20000 --deterministic --json \
        2>/dev/null > "$TMP/$task.$algo.$seed.json"
    done
  done
  "$BMIL" expert eval "$task" --episodes 10 --seed 20000 --json 2>/dev/null > "$TMP/$task.expert.json"
done
"$PY" - "$TMP" ${TASKS:-Humanoid Ant} <<'EOF'
import json
import sys
from pathlib import Path

import numpy as np

from bmil.envs import make_env

tmp, tasks = Path(sys.argv[1]), sys.argv[2:]
terms = ["survive", "forward", "ctrl", "contact"]
names = {"bmil": "BMIL", "gail-rf": "GAIL-RF"}


def read(path):
    text = path.read_text()
    return json.loads(text[text.index("{"):])


for task in tasks:
    env = make_env(task)
    # the survival pay per healthy step (Humanoid-v5 5, Ant-v5 1); HalfCheetah has none
    per_step = getattr(env.unwrapped, "_healthy_reward", np.nan)
    env.close()
    print(f"\n{task}-P (the expert on {task}), 10 deterministic episodes on seeds 20000-20009; "
          f"survive pays {per_step:g} per healthy step\n")
    print("| run | return | " + " | ".join(terms) + " | survive share | healthy steps | forward per step |")
    print("|---|---|" + "---|" * (len(terms) + 3))

    def row(name, ret, std, t):
        steps = t.get("survive", np.nan) / per_step
        std_text = "" if std is None else f" +- {std:.1f}"
        print(f"| {name} | {ret:.1f}{std_text} | " + " | ".join(f"{t.get(k, np.nan):.1f}" for k in terms)
              + f" | {t.get('survive', np.nan) / ret:.3f} | {steps:.1f} | {t.get('forward', np.nan) / steps:.2f} |")

    for algo in ("bmil", "gail-rf"):
        runs = [read(tmp / f"{task}.{algo}.{s}.json") for s in range(3)]
        for s, r in enumerate(runs):
            row(f"{names[algo]} seed {s}", r["return_mean"], r["return_std"],
                {k.removeprefix("reward_"): v for k, v in r["reward_terms"].items()})
        mean = {k: float(np.mean([r["reward_terms"].get(f"reward_{k}", np.nan) for r in runs])) for k in terms}
        row(f"{names[algo]}, mean of seeds 0-2", float(np.mean([r["return_mean"] for r in runs])), None, mean)
    e = read(tmp / f"{task}.expert.json")
    row("the expert", e["return_mean"], e["return_std"], {k.removeprefix("reward_"): v for k, v in e["reward_terms"].items()})
EOF
