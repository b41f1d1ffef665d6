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

from bmil.algos.config import LossConfig
from bmil.experiments.plots import _read, band, finite_series, metrics_file, window_series
from bmil.utils.io import read_json

SATURATED = 0.95  # both D accuracies at or above this: D separates agent from expert (nearly) always
# An accuracy of exactly 19/20 is logged from float32 as 0.949999988 in a run's own metrics.csv but
# as 0.95 in a published one (6 digits); the tolerance makes both count it the same.
_SATURATED_TOL = 1e-6


def saturated(acc_agent, acc_expert) -> np.ndarray:
    """Per logged update: both of D's accuracies at or above ``SATURATED`` (NaN counts as not)."""
    lo = SATURATED - _SATURATED_TOL
    return (np.asarray(acc_agent, float) >= lo) & (np.asarray(acc_expert, float) >= lo)


def _run_config(run: Path) -> dict:
    """The config a run folder saved (``config.json``'s "config"), or {} where it has none."""
    return read_json(run / "config.json").get("config", {}) if (run / "config.json").exists() else {}


def run_diagnostics(run: str | Path, late_from: float = 0.5) -> dict:
    """Figures of a run folder (metrics.csv, and summary.json when finished). ``late_from``: the
    fraction of the run after which evaluations count as late (for their spread)."""
    run = Path(run)
    c = _read(metrics_file(run))
    steps = np.asarray(c["agent_steps"])
    total = steps[-1] if len(steps) else 0
    out = {"run": str(run), "agent_steps": int(total)}
    seed = _run_config(run).get("seed")
    if seed is not None:  # a run still going has its seed here only
        out["seed"] = seed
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
        both = saturated(c["disc_acc_agent"], c["disc_acc_expert"])
        out["saturated_share_last_third"] = float(both[third].mean())
        after = steps >= min(2_500_000, total / 2)
        out["saturated_share_after_2.5M"] = float(both[after].mean()) if after.any() else None
    if "steps_per_s" in c:  # as the run went: runs that shared the machine are slower
        out["steps_per_s_median"] = float(np.nanmedian(np.asarray(c["steps_per_s"])))
    if (run / "probe.json").exists():  # `bmil probe RUN`: how well the belief predicts the hidden sensors
        out["probe_r2"] = read_json(run / "probe.json").get("r2_overall")
    if "paper_return" in c:
        pr = np.asarray(c["paper_return"])
        tail = steps >= total * 0.9
        out["paper_metric_last10pct"] = float(np.nanmean(pr[tail]))
    return out


def _episode_length(steps: np.ndarray, episodes: np.ndarray) -> float | None:
    """Agent steps per episode ended, from the running episode count logged at ``steps``.

    Measured between the first and the last logged row where the count grew, not between the
    window's edges: where the streams end their episodes together (a time limit), the count jumps
    once per limit, and edges falling between jumps would miscount by up to one jump (about 10% on
    a 250k window of HalfCheetah's 1000-step episodes)."""
    grew = np.flatnonzero(np.diff(episodes) > 0) + 1
    if len(grew) >= 2:
        a, b = grew[0], grew[-1]
        return float((steps[b] - steps[a]) / (episodes[b] - episodes[a]))
    return float((steps[-1] - steps[0]) / (episodes[-1] - episodes[0])) if episodes[-1] > episodes[0] else None


def clip_factor(grad_norm, max_norm: float) -> np.ndarray:
    """The factor ``clip_grad_norm_`` scaled each logged update's gradients by, from the norm it
    logged before clipping (torch's own formula, with its 1e-6)."""
    return np.minimum(1.0, max_norm / (np.asarray(grad_norm, float) + 1e-6))


def windows(run: str | Path, width: int, start: int = 0, end: int | None = None) -> list[dict]:
    """Per window of ``width`` agent steps: the means of the training return (the paper's metric), D's
    accuracies and reward, the policy's std and the learning rate, the share of logged updates with D
    saturated, the mean length of the episodes that ended in it (``_episode_length``), the median
    (clipped-before) gradient norms, joint and of the model and D apart, and how much the clip at the
    run's ``loss.max_grad_norm`` scaled them (the share of updates scaled, the median factor); where a
    run's swings come from shows here."""
    run = Path(run)
    c = _read(metrics_file(run))
    max_norm = float(_run_config(run).get("loss", {}).get("max_grad_norm", LossConfig.max_grad_norm))
    steps = np.asarray(c["agent_steps"], float)
    end = steps[-1] if end is None else end
    col = lambda k: np.asarray(c[k], float) if k in c else np.full(len(steps), np.nan)
    out = []
    for lo in np.arange(start, end, width):
        m = (steps >= lo) & ((steps < lo + width) | ((lo + width >= end) & (steps <= end)))  # the last one closed
        if not m.any():
            continue
        ag, ex = col("disc_acc_agent")[m], col("disc_acc_expert")[m]
        row = {"from": int(lo), "to": int(lo + width), "saturated_share": float(saturated(ag, ex).mean())}
        for k in ("paper_return", "disc_acc_agent", "disc_acc_expert", "gail_reward", "policy_std", "lr"):
            row[k] = float(np.nanmean(col(k)[m])) if np.isfinite(col(k)[m]).any() else None
        row["episode_length"] = _episode_length(steps[m], col("episodes")[m])
        for k in ("grad_norm", "grad_norm_model", "grad_norm_disc"):  # the parts: logged from commit 08bf42d on
            v = col(k)[m]
            row[f"{k}_median"] = float(np.nanmedian(v)) if np.isfinite(v).any() else None
        g = col("grad_norm")[m]
        g = g[np.isfinite(g)]
        f = clip_factor(g, max_norm)
        row["clip_share"] = float((f < 1).mean()) if len(f) else None
        row["clip_factor_median"] = float(np.median(f)) if len(f) else None
        out.append(row)
    return out


def _fmt(v, nd=0):
    return "-" if v is None else f"{v:.{nd}f}"


def markdown(groups: list[tuple[str, list[Path]]]) -> str:
    """One row per run, then each group's mean over its runs, of the figures a study compares."""
    head = ("| config | seed | steps | final (episodes) | deterministic | paper metric, last 1% | periodic evals, "
            "second half: mean [min, max], std | D acc agent / expert, last third | both >= 0.95, last third | "
            "policy std | steps/s (median) | probe R^2 |")
    lines = [head, "|---" * 12 + "|"]
    means = []
    for label, runs in groups:
        ds = [run_diagnostics(r) for r in runs]
        for d in ds:
            fin = f"{_fmt(d.get('final'))} +- {_fmt(d.get('final_std'))} ({d.get('final_episodes')})" \
                if "final" in d else "running"
            lines.append(
                f"| {label} | {d.get('seed', Path(d['run']).name)} | {d['agent_steps'] / 1e6:.2f}M | {fin} | "
                f"{_fmt(d.get('deterministic'))} | {_fmt(d.get('paper_metric_last1pct'))} | "
                f"{_fmt(d.get('late_eval_mean'))} [{_fmt(d.get('late_eval_min'))}, {_fmt(d.get('late_eval_max'))}], "
                f"{_fmt(d.get('late_eval_std'))} | {_fmt(d.get('disc_acc_agent_last_third'), 2)} / "
                f"{_fmt(d.get('disc_acc_expert_last_third'), 2)} | {_fmt(d.get('saturated_share_last_third'), 3)} | "
                f"{_fmt(d.get('policy_std_last_third'), 2)} | {_fmt(d.get('steps_per_s_median'))} | "
                f"{_fmt(d.get('probe_r2'), 3)} |")
        done = [d for d in ds if "final" in d]
        if done:
            mean = lambda k: float(np.mean([d[k] for d in done if d.get(k) is not None])) if any(
                d.get(k) is not None for d in done) else None
            sd = float(np.std([d["final"] for d in done], ddof=1)) if len(done) > 1 else None
            means.append(f"| {label} | {len(done)} | {_fmt(mean('final'))}" + (f" +- {_fmt(sd)}" if sd else "")
                         + f" | {_fmt(mean('deterministic'))} | {_fmt(mean('paper_metric_last1pct'))} | "
                         f"{_fmt(mean('late_eval_std'))} | {_fmt(mean('saturated_share_last_third'), 3)} | "
                         f"{_fmt(mean('steps_per_s_median'))} | {_fmt(mean('probe_r2'), 3)} |")
    out = "\n".join(lines)
    if means:
        out += ("\n\nMeans over each config's finished runs (final: mean +- std over seeds):\n\n"
                "| config | seeds | final | deterministic | paper metric, last 1% | std of late periodic evals | "
                "both >= 0.95, last third | steps/s | probe R^2 |\n" + "|---" * 9 + "|\n" + "\n".join(means))
    return out + "\n"


FIGURE_PANELS = (("paper_return", "training return (the paper's metric)"),
                 ("eval_return_stochastic", "periodic evaluation (10 episodes)"),
                 ("disc_acc_agent", "D accuracy on agent data"), ("disc_acc_expert", "D accuracy on expert data"))


def study_figure(groups: list[tuple[str, list[Path]]], path: str | Path, start: float = 0,
                 end: float | None = None) -> Path:
    """One panel per figure of FIGURE_PANELS against agent steps from ``start`` to ``end``, one band
    (seeds' raw curves faint, the mean of the smoothed curves, one std) per label. The range is cut
    before smoothing, so a short run and the same steps of longer ones are smoothed alike."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(FIGURE_PANELS), figsize=(4.2 * len(FIGURE_PANELS), 3.4))
    logs = [(label, [_read(metrics_file(r)) for r in runs]) for label, runs in groups]
    for ax, (key, title) in zip(axes, FIGURE_PANELS):
        for i, (label, cs) in enumerate(logs):
            series = [window_series(finite_series(c, key), start, end) for c in cs]
            series = [sr for sr in series if sr is not None]
            if series:
                band(ax, series, label, color=f"C{i}", start=start)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("agent steps")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run folders, or LABEL=FOLDER with FOLDER holding seed<k> run folders "
                                           "(with --markdown)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--markdown", action="store_true", help="a study table: one row per run, then each label's means")
    p.add_argument("--windows", type=float, default=None, metavar="STEPS",
                   help="per window of this many agent steps: training return, D, reward, policy std, lr")
    p.add_argument("--from", dest="start", type=float, default=0, help="with --windows or --plot: the first step")
    p.add_argument("--to", dest="end", type=float, default=None, help="with --windows or --plot: the last step")
    p.add_argument("--plot", default=None, metavar="PNG",
                   help="with --markdown: also a figure of the labels' curves (mean and std over seeds)")
    a = p.parse_args(argv)
    if (a.start or a.end is not None) and not (a.windows or a.plot):
        p.error("--from and --to bound --windows or the --plot figure; give one of those with them")
    if a.start < 0 or (a.end is not None and a.end <= a.start):
        given = f"--from {a.start:g}" + ("" if a.end is None else f" --to {a.end:g}")
        p.error(f"{given}: the range of agent steps must start at 0 or later, and --to must be above --from")
    groups = []
    if a.markdown:
        for item in a.runs:
            label, _, folder = item.rpartition("=")
            folder = Path(folder)
            runs = sorted(d for d in folder.glob("seed*") if metrics_file(d).exists()) or [folder]
            groups.append((label or folder.name, runs))
    folders = [r for _, runs in groups for r in runs] if a.markdown else [Path(r) for r in a.runs]
    missing = [str(r) for r in folders if not metrics_file(r).exists()]
    if missing:
        print(f"diagnostics: error: no run (metrics.csv) in {', '.join(missing)}; give run folders, or with "
              f"--markdown LABEL=FOLDER where FOLDER holds seed<k> run folders", file=sys.stderr)
        return 2
    if a.markdown:
        print(markdown(groups), end="")
        if a.plot:
            study_figure(groups, a.plot, a.start, a.end)
        return 0
    if a.windows:
        for r in a.runs:
            print(f"{r}\n| agent steps | training return | D acc agent / expert | both >= {SATURATED} | "
                  f"D reward | policy std | lr | episode length | grad norm (median) | model / D grad norm (median) | "
                  f"clipped: share (median factor) |\n" + "|---" * 11 + "|")
            for w in windows(r, int(a.windows), int(a.start), None if a.end is None else int(a.end)):
                print(f"| {w['from'] / 1e6:.2f}-{w['to'] / 1e6:.2f}M | {_fmt(w['paper_return'])} | "
                      f"{_fmt(w['disc_acc_agent'], 2)} / {_fmt(w['disc_acc_expert'], 2)} | {_fmt(w['saturated_share'], 2)} | "
                      f"{_fmt(w['gail_reward'], 2)} | {_fmt(w['policy_std'], 2)} | "
                      f"{'-' if w['lr'] is None else format(w['lr'], '.1e')} | {_fmt(w['episode_length'])} | "
                      f"{_fmt(w['grad_norm_median'], 1)} | "
                      f"{_fmt(w['grad_norm_model_median'], 2)} / {_fmt(w['grad_norm_disc_median'], 2)} | "
                      f"{_fmt(w['clip_share'], 2)} ({_fmt(w['clip_factor_median'], 3)}) |")
        return 0
    rows = [run_diagnostics(r) for r in a.runs]
    print(json.dumps(rows, indent=2 if not a.json else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
