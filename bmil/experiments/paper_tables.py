"""`bmil report --paper-tables`: the paper's Tables 1 and 2 from a grid of runs, beside its numbers.

Each cell is mean +- std over seeds of a statistic, with the paper's number and the seed count.
The tables use the paper's own metric: the mean, over the 24 agent environments, of each one's
latest finished training episode (logged every ``run.log_every`` updates), averaged over the
last 1% of training (``summary.json`` ``paper_return_last1pct``). A second table gives the
final evaluation (``run.final_eval_episodes`` episodes on seeds training never uses).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from bmil.envs import TASKS, parse_task
from bmil.experiments.plots import band, finite_series
from bmil.experiments.report import _metrics, collect
from bmil.utils.io import git_commit

# the paper's row order and names
ROWS = [("InvertedDoublePendulum", "Inv.DoublePend."), ("Hopper", "Hopper"), ("Ant", "Ant"),
        ("Walker2d", "Walker"), ("Humanoid", "Humanoid"), ("HalfCheetah", "Half-cheetah")]
TABLE1 = [("gail", "GAIL"), ("gail-stack", "GAIL + Obs. stack"), ("bmil", "BMIL")]
TABLE2 = [("gail-rr", "GAIL-RR"), ("gail-rf", "GAIL-RF"), ("bmil", "BMIL")]
ALGOS = ["bmil", "gail-rf", "gail-rr", "gail", "gail-stack"]
STATS = {
    "paper": ("paper_return_last1pct", "the paper's metric (each agent environment's latest finished training "
                                       "episode, averaged over the 24 environments and over the last 1% of training)"),
    "eval": ("final_return_mean", "the final evaluation (stochastic policy, on seeds never used in training)"),
}


def _cells(runs: list[dict], view: str = "P") -> dict:
    """(base task, algo) -> list of finished runs' summaries, for the given view."""
    out = defaultdict(list)
    for r in runs:
        s = r["summary"]
        if s is None:
            continue
        try:
            spec, v = parse_task(r["task"])
        except ValueError:
            continue
        if str(v) == view and r["algo"] in ALGOS:
            out[(spec.name, r["algo"])].append(s)
    return out


def _values(summaries: list[dict], key: str) -> np.ndarray:
    return np.array([s[key] for s in summaries if s.get(key) is not None], float)


def _cell(vals: np.ndarray, paper: float | None) -> str:
    if not len(vals):
        return f"- ({paper:.0f})" if paper is not None else "-"
    mean, sd = vals.mean(), vals.std(ddof=1) if len(vals) > 1 else float("nan")
    ours = f"{mean:.0f} +- {sd:.0f}" if len(vals) > 1 else f"{mean:.0f}"
    gap = ""
    if paper is not None and len(vals) > 1 and sd > 0:
        gap = f", {(mean - paper) / sd:+.1f} sd"
    return f"{ours} ({paper:.0f}{gap}) [n={len(vals)}]" if paper is not None else f"{ours} [n={len(vals)}]"


def _table(cells: dict, columns, key: str, expert_col: bool) -> list[str]:
    head = "| task | " + " | ".join(name for _, name in columns) + (" | expert (dataset) |" if expert_col else " |")
    lines = [head, "|---|" + "---|" * (len(columns) + expert_col)]
    for task, name in ROWS:
        spec = TASKS[task]
        row = []
        for algo, _ in columns:
            row.append(_cell(_values(cells.get((task, algo), []), key), spec.paper_results.get("P", {}).get(algo)))
        if expert_col:
            ex = [s["expert_return"] for a in ALGOS for s in cells.get((task, a), [])]
            row.append(f"{np.mean(ex):.0f} ({spec.expert_target:.0f})" if ex else f"- ({spec.expert_target:.0f})")
        lines.append(f"| {name} | " + " | ".join(row) + " |")
    return lines


def _normalized(cells: dict, key: str) -> tuple[list[str], dict]:
    """Expert-normalized means (ours by the dataset's return, the paper's by its expert level)."""
    lines = ["| task | " + " | ".join(ALGOS) + " |", "|---|" + "---|" * len(ALGOS)]
    scores = defaultdict(dict)  # algo -> task -> per-seed normalized scores
    for task, name in ROWS:
        spec, row = TASKS[task], []
        for algo in ALGOS:
            ss = cells.get((task, algo), [])
            v = np.array([s[key] / s["expert_return"] for s in ss if s.get(key) is not None])
            p = spec.paper_results.get("P", {}).get(algo)
            paper = f" ({p / spec.expert_target:.2f})" if p is not None else ""
            row.append(f"{v.mean():.2f}{paper}" if len(v) else f"-{paper}")
            if len(v):
                scores[algo][task] = v
        lines.append(f"| {name} | " + " | ".join(row) + " |")
    return lines, scores


def _order(cells: dict, key: str) -> list[str]:
    """Where the paper's order BMIL > GAIL-RF > {GAIL, GAIL+stack} holds on the means, and where not."""
    lines = []
    for task, name in ROWS:
        m = {a: _values(cells.get((task, a), []), key) for a in ALGOS}
        if not all(len(m[a]) for a in ("bmil", "gail-rf", "gail", "gail-stack")):
            continue
        mu = {a: v.mean() for a, v in m.items() if len(v)}
        ok = mu["bmil"] > mu["gail-rf"] > max(mu["gail"], mu["gail-stack"])
        lines.append(f"| {name} | {'yes' if ok else 'no'} | " + " > ".join(
            f"{a} {mu[a]:.0f}" for a in sorted(mu, key=mu.get, reverse=True)) + " |")
    return (["| task | BMIL > GAIL-RF > {GAIL, GAIL+stack} | means, highest first |", "|---|---|---|"] + lines
            if lines else [])


def _iqm(scores: dict, out: Path) -> list[str]:
    """rliable IQM of expert-normalized scores over tasks and seeds, with 95% stratified-bootstrap CIs."""
    tasks = [t for t, _ in ROWS if all(t in scores.get(a, {}) for a in scores)]
    algos = [a for a in ALGOS if a in scores and tasks]
    if not algos:
        return ["Not enough finished runs for the aggregate (every method needs runs on the same tasks)."]
    n = min(len(scores[a][t]) for a in algos for t in tasks)
    if n * len(tasks) < 3:
        return ["Not enough finished runs for the aggregate (at least 3 runs per method)."]
    from rliable import library as rly
    from rliable import metrics

    mats = {a: np.array([scores[a][t][:n] for t in tasks]).T for a in algos}  # (runs, tasks)
    points, cis = rly.get_interval_estimates(mats, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=2000)
    lines = [f"Over {len(tasks)} tasks x {n} seeds:", "", "| method | IQM | 95% CI |", "|---|---|---|"]
    lines += [f"| {a} | {points[a][0]:.2f} | [{cis[a][0][0]:.2f}, {cis[a][1][0]:.2f}] |" for a in algos]
    return lines


def _figure(runs: list[dict], out: Path) -> Path:
    """Six panels like the paper's Figure 7: the paper's metric vs agent steps, mean and std over seeds
    of the smoothed curves, the seeds' raw curves faint behind."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    colors = dict(zip(ALGOS, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for ax, (task, name) in zip(axes.flat, ROWS):
        for algo in ALGOS:
            series = [finite_series(_metrics(r), "paper_return") for r in runs
                      if r["algo"] == algo and r["summary"] is not None and str(parse_task(r["task"])[1]) == "P"
                      and parse_task(r["task"])[0].name == task]
            series = [x for x in series if x is not None]
            if series:
                band(ax, series, algo, colors[algo])
        paper = TASKS[task].paper_results.get("P", {}).get("bmil")
        if paper is not None:
            ax.axhline(paper, color="k", ls=":", lw=0.8, label="paper BMIL")
        ax.set(title=f"{name} (-P)", xlabel="agent steps", ylabel="mean episode return")
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = out / "paper_curves.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_paper_tables(paths: list[str | Path], out: str | Path, command: str) -> Path:
    out = Path(out)
    runs, missing = collect(paths)
    out.mkdir(parents=True, exist_ok=True)
    cells = _cells(runs)
    lines = ["# The paper's Tables 1 and 2", "",
             f"Rebuilt by `{command}` at commit {git_commit()}, from {sum(r['summary'] is not None for r in runs)} "
             f"finished runs.", "",
             "Each cell: ours, mean +- std over seeds (sample std), then in brackets the paper's number (5 seeds, "
             "10M paper timesteps = 7.5M agent steps) and the gap in units of our seeds' std, and `[n=...]` our "
             "seed count. A gap beyond about +-2 sd is more than the seed spread explains.", ""]
    for stat, (key, what) in STATS.items():
        title = "Tables with the paper's metric" if stat == "paper" else "Tables with the final evaluation"
        lines += [f"## {title}", "", f"Statistic: {what}.", "",
                  "**Table 1** (GAIL, GAIL + observation stack, BMIL, expert):", ""]
        lines += _table(cells, TABLE1, key, expert_col=True)
        lines += ["", "**Table 2** (GAIL with recurrent networks):", ""]
        lines += _table(cells, TABLE2, key, expert_col=False)
        lines += [""]
    norm, scores = _normalized(cells, STATS["paper"][0])
    lines += ["## Expert-normalized", "",
              "The paper's metric divided by the expert's return (ours: the mean return of the 50 demonstrations; in "
              "brackets the paper's number divided by its expert level):", ""] + norm + [""]
    lines += ["## Aggregate", "", "rliable interquartile mean of the expert-normalized paper metric:", ""]
    lines += _iqm(scores, out) + [""]
    order = _order(cells, STATS["paper"][0])
    if order:
        lines += ["## The paper's order", ""] + order + [""]
    fig = _figure(runs, out)
    lines += ["## Learning curves", "", "The paper's metric vs agent steps; lines are the mean over seeds of curves "
              "smoothed over 5% of each run, bands one std, each seed's raw curve faint behind.", "",
              f"![learning curves]({fig.name})", ""]
    if missing:
        lines += ["## Runs not yet finished", ""] + [f"- {m}" for m in missing] + [""]
    path = out / "paper-tables.md"
    path.write_text("\n".join(lines) + "\n")
    return path
