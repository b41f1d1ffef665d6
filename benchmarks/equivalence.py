"""Same seed, same numbers: the losses of the first N updates of a short run, as JSON.

    python benchmarks/equivalence.py --task InvertedPendulum-P --updates 30 > a.json
Run it at two commits (e.g. before and after a speed change) and compare with --compare a.json b.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile

import numpy as np


def run(task: str, updates: int, algo: str, sets: list[str] = ()) -> dict:
    # imported here, not above: --compare reads two JSON files and needs neither torch nor the trainer
    import torch

    from bmil.algos.presets import make_config, override
    from bmil.algos.trainer import Trainer

    torch.set_num_threads(1)
    cfg = make_config(algo, task, 0, progress=False, eval_every=0)
    override(cfg, list(sets))
    with tempfile.TemporaryDirectory() as d:
        tr = Trainer(cfg, d)
        # replay streams go live after 32 episodes; fill it from the run itself first
        rows = [tr.update() for _ in range(updates)]
        with torch.no_grad():
            params = float(sum(p.double().sum() for p in tr.model.parameters()))
    return {"task": task, "algo": algo, "updates": updates, "param_sum": params,
            "stats": {k: [r.get(k) for r in rows] for k in rows[-1]}}


def _worst(a: dict, b: dict, n: int) -> float:
    worst = 0.0
    for k in a["stats"]:
        x = np.array([v if v is not None else np.nan for v in a["stats"][k][:n]], float)
        y = np.array([v if v is not None else np.nan for v in b["stats"].get(k, [])[:n]], float)
        if len(x) != len(y):
            return float("inf")
        m = np.isfinite(x) & np.isfinite(y)
        if m.any():
            worst = max(worst, float(np.max(np.abs(x[m] - y[m]) / (np.abs(x[m]) + 1e-6))))
    return worst


def compare(a: dict, b: dict) -> int:
    """Worst relative difference of every logged loss over the first n updates. Training is chaotic:
    rounding differences grow with n, so the verdict looks at the first 20 updates."""
    n_all = min(a["updates"], b["updates"])
    for n in (1, 5, 20, 60, n_all):
        if n <= n_all:
            print(f"first {n:4d} updates: worst relative difference {_worst(a, b, n):.1e}")
    ok = _worst(a, b, min(20, n_all)) < 1e-4
    print("same numbers up to floating-point noise" if ok else "DIFFERENT")
    return 0 if ok else 1


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="InvertedPendulum-P")
    p.add_argument("--algo", default="bmil")
    p.add_argument("--updates", type=int, default=30)
    p.add_argument("--compare", nargs=2, default=None)
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="config overrides, e.g. the pre-2026-12-13 behaviour (docs/method.md lists them)")
    a = p.parse_args()
    if a.compare:
        sys.exit(compare(*(json.load(open(f)) for f in a.compare)))
    print(json.dumps(run(a.task, a.updates, a.algo, a.set)))
