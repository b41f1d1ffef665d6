"""What one run's logs say about its stability: returns, the spread of its periodic evaluations,
its discriminator's accuracies and how often it saturated, its policy's noise.

    python -m bmil.experiments.diagnostics RUN [RUN ...] [--json]

``bmil report`` and the study tables of docs/results/ are built from these figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bmil.experiments.plots import _read
from bmil.utils.io import read_json

SATURATED = 0.95  # both D accuracies at or above this: D separates agent from expert (nearly) always


def run_diagnostics(run: str | Path, late_from: float = 0.5) -> dict:
    """Figures of a run folder (metrics.csv, and summary.json when finished). ``late_from``: the
    fraction of the run after which evaluations count as late (for their spread)."""
    run = Path(run)
    c = _read(run / "metrics.csv")
    steps = np.asarray(c["agent_steps"])
    total = steps[-1] if len(steps) else 0
    out = {"run": str(run), "agent_steps": int(total)}
    s = read_json(run / "summary.json") if (run / "summary.json").exists() else None
    if s is not None:
        out.update(final=s["final_return_mean"], final_std=s["final_return_std"],
                   final_episodes=s.get("eval_episodes"), deterministic=s["final_return_deterministic_mean"],
                   paper_metric_last1pct=s.get("paper_return_last1pct"), seed=s["seed"])
    ev = np.asarray(c.get("eval_return_stochastic", []))
    m = np.isfinite(ev)
    evs, evx = ev[m], steps[m]
    late = evs[evx >= late_from * total]
    out["evals"] = [round(float(v), 1) for v in evs]
    if len(late):
        out.update(late_eval_min=float(late.min()), late_eval_max=float(late.max()), late_eval_std=float(late.std()),
                   late_eval_mean=float(late.mean()), late_evals=len(late))
    third = steps >= total * 2 / 3
    for k in ("disc_acc_agent", "disc_acc_expert", "policy_std", "gail_reward"):
        if k in c:
            out[f"{k}_last_third"] = float(np.nanmean(np.asarray(c[k])[third]))
    if "disc_acc_agent" in c:
        both = (np.asarray(c["disc_acc_agent"]) >= SATURATED) & (np.asarray(c["disc_acc_expert"]) >= SATURATED)
        out["saturated_share_last_third"] = float(both[third].mean())
        after = steps >= min(2_500_000, total / 2)
        out["saturated_share_after_2.5M"] = float(both[after].mean()) if after.any() else None
    if "paper_return" in c:
        pr = np.asarray(c["paper_return"])
        tail = steps >= total * 0.9
        out["paper_metric_last10pct"] = float(np.nanmean(pr[tail]))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    rows = [run_diagnostics(r) for r in a.runs]
    print(json.dumps(rows, indent=2 if not a.json else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
