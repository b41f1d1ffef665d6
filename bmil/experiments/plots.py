"""Plots of one training run from its metrics.csv."""

from __future__ import annotations

import csv
import gzip
from pathlib import Path

import numpy as np


def metrics_file(run_dir: str | Path) -> Path:
    """A run's metrics: metrics.csv, or metrics.csv.gz in published results."""
    p = Path(run_dir) / "metrics.csv"
    return p if p.exists() or not p.with_suffix(".csv.gz").exists() else p.with_suffix(".csv.gz")


def open_metrics(path: str | Path):
    """A metrics file opened as text, gzipped (published) or not."""
    path = Path(path)
    return gzip.open(path, "rt") if path.suffix == ".gz" else open(path)


def _read(path: Path) -> dict[str, list]:
    with open_metrics(path) as f:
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


def smooth(y, frac: float = 0.05):
    """A centred moving average over ``frac`` of the series (at least 1 point), NaNs ignored."""
    y = np.asarray(y, float)
    w = max(1, int(len(y) * frac)) | 1
    ok = np.isfinite(y)
    pad = w // 2
    num = np.convolve(np.pad(np.where(ok, y, 0.0), pad, mode="edge"), np.ones(w), "valid")
    den = np.convolve(np.pad(ok.astype(float), pad, mode="edge"), np.ones(w), "valid")
    return np.where(den > 0, num / np.maximum(den, 1), np.nan)


def finite_series(c: dict, key: str):
    """(agent steps, values) of one metrics column where the values are finite, or None if < 2 points."""
    if c is None or key not in c:
        return None
    x, y = np.asarray(c["agent_steps"]), np.asarray(c[key])
    m = np.isfinite(y)
    return (x[m], y[m]) if m.sum() >= 2 else None


def window_series(sr, start: float = 0, end: float | None = None):
    """The part of a (agent steps, values) series with start <= steps <= end, or None if < 2 points."""
    if sr is None:
        return None
    x, y = sr
    m = (x >= start) & (x <= (np.inf if end is None else end))
    return (x[m], y[m]) if m.sum() >= 2 else None


def band(ax, series: list, label: str, color=None, points: int = 200, start: float = 0) -> None:
    """Several seeds' curves on one axis: each raw curve faint, the mean over seeds of the smoothed
    curves as a line and one std as a band (from ``start`` over the steps all of them reached)."""
    for x, y in series:
        line, = ax.plot(x, y, color=color, alpha=0.12, lw=0.5)
        color = line.get_color()
    grid = np.linspace(start, min(x[-1] for x, _ in series), points)
    ys = np.stack([np.interp(grid, x, smooth(y)) for x, y in series])
    mu, sd = ys.mean(0), ys.std(0)
    ax.plot(grid, mu, color=color, label=f"{label} ({len(series)} seed{'s' if len(series) > 1 else ''})")
    ax.fill_between(grid, mu - sd, mu + sd, color=color, alpha=0.2)


def plot_run(run_dir: str | Path, dpi: int = 90) -> Path:
    """Write training.png: returns, discriminator accuracy and every loss term vs agent steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    run_dir = Path(run_dir)
    out = run_dir / "training.png"
    c = _read(metrics_file(run_dir)) if metrics_file(run_dir).exists() else {}
    if "agent_steps" not in c:  # a run of fewer than run.log_every updates logs no row
        fig = plt.figure(figsize=(6, 2))
        fig.text(0.5, 0.5, "no metrics logged: the run had fewer updates than run.log_every", ha="center")
        fig.savefig(out, dpi=dpi)
        plt.close(fig)
        return out
    x = np.asarray(c["agent_steps"])
    xlabel = "agent steps"
    if not np.nanmax(x, initial=0) and "bc_samples" in c:  # behavioural cloning takes no agent steps
        x, xlabel = np.asarray(c["bc_samples"]), "expert transitions"
    fig, ax = plt.subplots(1, 3, figsize=(15, 4))
    for key, lab in (("train_return", "training episodes (last 10)"), ("paper_return", "the paper's metric")):
        if key in c:
            line, = ax[0].plot(x, c[key], alpha=0.2, lw=0.6)
            ax[0].plot(x, smooth(c[key]), color=line.get_color(), label=f"{lab}, smoothed")
    for key, lab in (("eval_return_stochastic", "eval, stochastic"), ("eval_return_deterministic", "eval, deterministic")):
        y = np.asarray(c.get(key, []))
        m = np.isfinite(y)
        if m.any():
            ax[0].plot(x[m], y[m], "o-", label=lab)
    ax[0].set(title="true task return", xlabel=xlabel)
    ax[0].legend()
    for key, lab in (("disc_acc_agent", "D accuracy, agent"), ("disc_acc_expert", "D accuracy, expert")):
        line, = ax[1].plot(x, c[key], alpha=0.2, lw=0.6)
        ax[1].plot(x, smooth(c[key]), color=line.get_color(), label=f"{lab}, smoothed")
    ax[1].set(title="discriminator", xlabel=xlabel, ylim=(0, 1.05))
    ax[1].legend()
    for k in c:
        if k.startswith("reg_") or k in ("policy_loss", "value_loss", "disc_loss", "imitation_loss"):
            y = np.asarray(c[k])
            if np.isfinite(y).any():
                ax[2].plot(x, smooth(np.abs(y)), label=k, lw=0.8)
    ax[2].set(title="loss terms (absolute value, smoothed)", xlabel=xlabel, yscale="log")
    ax[2].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
