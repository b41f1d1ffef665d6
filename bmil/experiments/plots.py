"""Plots of one training run from its metrics.csv."""

from __future__ import annotations

import csv
from pathlib import Path


def _read(path: Path) -> dict[str, list]:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    cols: dict[str, list] = {k: [] for k in (rows[0].keys() if rows else [])}
    for r in rows:
        for k in cols:
            v = r.get(k, "")
            try:
                cols[k].append(float(v) if v != "" else float("nan"))
            except ValueError:
                cols[k].append(float("nan"))
    return cols


def plot_run(run_dir: str | Path) -> Path:
    """Write training.png: returns, discriminator accuracy and every loss term vs agent steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    run_dir = Path(run_dir)
    out = run_dir / "training.png"
    c = _read(run_dir / "metrics.csv") if (run_dir / "metrics.csv").exists() else {}
    if "agent_steps" not in c:  # a run of fewer than run.log_every updates logs no row
        fig = plt.figure(figsize=(6, 2))
        fig.text(0.5, 0.5, "no metrics logged: the run had fewer updates than run.log_every", ha="center")
        fig.savefig(out, dpi=90)
        plt.close(fig)
        return out
    x = np.asarray(c["agent_steps"])
    xlabel = "agent steps"
    if not np.nanmax(x, initial=0) and "bc_samples" in c:  # behavioural cloning takes no agent steps
        x, xlabel = np.asarray(c["bc_samples"]), "expert transitions"
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    ax[0].plot(x, c["train_return"], label="training episodes (stochastic)", alpha=0.7)
    for key, lab in (("eval_return_stochastic", "eval, stochastic"), ("eval_return_deterministic", "eval, deterministic")):
        y = np.asarray(c.get(key, []))
        m = np.isfinite(y)
        if m.any():
            ax[0].plot(x[m], y[m], "o-", label=lab)
    ax[0].set(title="true task return", xlabel=xlabel)
    ax[0].legend()
    ax[1].plot(x, c["disc_acc_agent"], label="D accuracy, agent")
    ax[1].plot(x, c["disc_acc_expert"], label="D accuracy, expert")
    ax[1].set(title="discriminator", xlabel=xlabel, ylim=(0, 1.05))
    ax[1].legend()
    for k in c:
        if k.startswith("reg_") or k in ("policy_loss", "value_loss", "disc_loss", "imitation_loss"):
            y = np.asarray(c[k])
            if np.isfinite(y).any():
                ax[2].plot(x, np.abs(y), label=k, lw=0.8)
    ax[2].set(title="loss terms (absolute value)", xlabel=xlabel, yscale="log")
    ax[2].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
