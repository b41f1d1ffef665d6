"""`bmil report`: paper-style tables, learning curves and aggregate statistics from run folders."""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import sys
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

from bmil.algos.config import ConfigError, TrainConfig
from bmil.algos.presets import make_config
from bmil.data.dataset import demos_path
from bmil.experiments.paper import paper_value
from bmil.experiments.plots import _read, band, finite_series, metrics_file
from bmil.utils.io import git_commit, read_json


SUMMARY_KEYS = ("final_return_mean", "final_return_deterministic_mean", "agent_steps", "expert_return")


def _warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr)


def _read_or_skip(path: Path, what: str, need: tuple = ()) -> dict | None:
    """A JSON object from ``path``, or None with a warning that names the file and what is wrong with it."""
    try:
        obj = read_json(path)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        _warn(f"{path}: unreadable {what} ({type(e).__name__}: {e}); skipping it")
        return None
    missing = [k for k in need if not isinstance(obj, dict) or k not in obj]
    if not isinstance(obj, dict) or missing:
        _warn(f"{path}: {what} lacks {missing if isinstance(obj, dict) else 'a JSON object'}; skipping it")
        return None
    return obj


def collect(paths: list[str | Path]) -> tuple[list[dict], list[str]]:
    """All run folders under ``paths`` and the runs that sweep manifests expect but lack a summary.

    A missing folder, or no run at all, is an error; an unreadable run is named on stderr and skipped."""
    runs, seen, missing, skipped = [], set(), [], 0
    roots = list(map(Path, paths))
    for root in roots:
        if not root.exists():
            raise FileNotFoundError(f"no such folder: {root}")
        if not root.is_dir():
            raise ValueError(f"{root} is not a folder; pass run or sweep folders")
    empty = []
    for root in roots:
        configs, manifests = sorted(root.rglob("config.json")), sorted(root.rglob("sweep.json"))
        if not configs and not manifests:
            empty.append(root)
        for cfgp in configs:
            d = cfgp.parent.resolve()
            if d in seen:
                continue
            seen.add(d)
            top = _read_or_skip(cfgp, "run config", ("config",))
            c = top["config"] if top is not None else None
            if c is not None and not (isinstance(c, dict) and all(k in c for k in ("algo", "task", "seed"))):
                _warn(f"{cfgp}: run config lacks algo, task or seed; skipping it")
                c = None
            if c is None:
                skipped += 1
                missing.append(f"{d}: unreadable config.json (skipped)")
                continue
            # runs on another dataset than the task's own are a different experiment: never pool them
            algo = c["algo"] if _own_dataset(c) else f"{c['algo']} [{Path(c['demos_path']).stem}]"
            run = {"dir": d, "algo": algo, "task": c["task"], "seed": c["seed"], "summary": None, "probe": None,
                   "budget": (c.get("run") or {}).get("timesteps"), "demos_sha256": top.get("demos_sha256"),
                   "settings": training_settings(c)}
            if (d / "summary.json").exists():
                run["summary"] = _read_or_skip(d / "summary.json", "run summary", SUMMARY_KEYS)
                if run["summary"] is None:
                    skipped += 1
                    missing.append(f"{c['algo']} / {c['task']} / seed {c['seed']} ({d}): unreadable summary.json "
                                   f"(skipped)")
                    continue
                run["demos_sha256"] = run["demos_sha256"] or run["summary"].get("demos_sha256")
            if (d / "probe.json").exists():
                run["probe"] = _read_or_skip(d / "probe.json", "probe result", ("source", "r2_overall"))
            runs.append(run)
        for man in manifests:
            m = _read_or_skip(man, "sweep manifest", ("runs",))
            for spec in (m or {}).get("runs", []):
                members = [(k, Path(spec["out"]) / f"seed{k}") for k in spec["seeds"]] if spec.get("seeds") \
                    else [(spec["seed"], Path(spec["out"]))]
                for seed, d in members:
                    if not (d / "summary.json").exists():
                        missing.append(f"{spec['algo']} / {spec['task']} / seed {seed} ({d})")
    where = ", ".join(map(str, roots))
    if not runs and not missing:
        raise ValueError(f"no runs under {where} (no config.json found)")
    if not runs and skipped:
        raise ValueError(f"no readable runs under {where}: {skipped} skipped (see the warnings above)")
    for root in empty:  # beside folders that have runs
        _warn(f"no runs under {root} (no config.json found)")
    _split_datasets(runs)
    _split_configs(runs)
    _split_budgets(runs)
    missing = sorted(set(missing))
    for r in runs:
        if r["summary"] is None:
            tag = f"{r['algo']} / {r['task']} / seed {r['seed']} ({r['dir']}): not finished"
            if not any(str(r["dir"]) in m for m in missing):
                missing.append(tag)
    return runs, missing


def _split_datasets(runs: list[dict]) -> None:
    """Never pool runs of one algorithm on one task trained on different datasets (``demos_sha256``: another
    machine's regenerated dataset, another recording): each dataset gets its own column ``bmil [data 1a2b3c4d]``.
    Runs that predate the hash count as an unknown dataset and are split off only when the cell has several."""
    by = defaultdict(set)
    for r in runs:
        r["base_algo"] = r["algo"]
        if r["demos_sha256"]:
            by[(r["task"], r["algo"])].add(r["demos_sha256"])
    for r in runs:
        if len(by[(r["task"], r["base_algo"])]) > 1:
            r["algo"] = f"{r['base_algo']} [data {r['demos_sha256'][:8] if r['demos_sha256'] else 'unknown'}]"


def _datasets(runs: list[dict]) -> list[str]:
    """Which dataset each cell's runs trained on, and a note where a cell had to be split."""
    cells = defaultdict(lambda: defaultdict(list))
    for r in runs:
        cells[(r["task"], r["base_algo"])][r["demos_sha256"]].append(r["seed"])
    if not any(h for c in cells.values() for h in c):
        return []
    lines = ["## Datasets", "", "The demonstrations each run trained on, by content hash (`bmil demos info TASK` "
             "prints it; runs before the hash was recorded show `unknown`):", "",
             "| task | algo | dataset sha256 | seeds |", "|---|---|---|---|"]
    notes = []
    for (task, algo), hashes in sorted(cells.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        for h, seeds in sorted(hashes.items(), key=lambda kv: kv[0] or ""):
            lines.append(f"| {task} | {algo} | {h[:16] if h else 'unknown'} | {', '.join(map(str, sorted(seeds)))} |")
        if len([h for h in hashes if h]) > 1:
            notes.append(f"- **{algo} on {task} trained on {len([h for h in hashes if h])} different datasets**: its "
                         f"runs are reported in separate columns, one per dataset (`[data <hash>]`); a dataset "
                         f"regenerated on another machine differs from the shipped one.")
    return lines + ([""] + notes if notes else []) + [""]


# Fields that say where a run ran or how it was measured, not how it trained: a run.* field other
# than the precision, the simulator's implementation, and what identifies the run (the budget is
# compared on its own, the dataset by its hash).
_NOT_TRAINING = {"seed", "algo", "task", "demos_path", "rollout.env_backend"}


def _flat_settings(cfg: dict) -> dict:
    flat = {}
    for k, v in cfg.items():
        for f, x in (v.items() if isinstance(v, dict) else [(None, v)]):
            name = k if f is None else f"{k}.{f}"
            if name not in _NOT_TRAINING and not (k == "run" and f != "precision"):
                flat[name] = x
    return flat


def training_settings(config: dict) -> dict | None:
    """The settings a run trained with (section.field -> value; a config from before a field existed
    gets the value it ran with), or None where this version cannot read the config."""
    try:
        return _flat_settings(TrainConfig.from_dict(config).to_dict())
    except (ConfigError, TypeError, ValueError, KeyError):
        return None


def _preset_settings(algo: str, task: str) -> dict | None:
    try:
        return _flat_settings(make_config(algo, task).to_dict())
    except (ConfigError, ValueError, ImportError):  # a preset or task this version does not know
        return None


def _diff(settings: dict, ref: dict) -> dict:
    return {k: (v, ref.get(k)) for k, v in sorted(settings.items()) if ref.get(k) != v}


def _split_configs(runs: list[dict]) -> None:
    """Never present runs trained with other settings than their preset's defaults (``--set``, or the
    defaults of another version) as the preset: runs with its defaults keep the name, the others get a
    column per configuration, ``bmil [config 1a2b3c4d]``, and the report lists what differs. The
    paper's tables read only the plain names."""
    cells = defaultdict(lambda: defaultdict(list))
    for r in runs:
        r["config_diff"] = None
        if r["settings"] is not None:
            cells[(r["task"], r["algo"])][json.dumps(r["settings"], sort_keys=True, default=str)].append(r)
    for (task, algo), by in cells.items():
        ref = _preset_settings(algo.split(" [")[0], task)
        if ref is None:  # a preset or task unknown here: the cell's most common configuration keeps the name
            ref = max(by.values(), key=len)[0]["settings"]
        for key, rs in by.items():
            diff = _diff(rs[0]["settings"], ref)
            for r in rs:
                r["config_diff"] = diff
                if diff:
                    r["algo"] = f"{algo} [config {hashlib.sha256(key.encode()).hexdigest()[:8]}]"


def _configs(runs: list[dict]) -> list[str]:
    """The settings of each column that did not train with its preset's defaults."""
    seen = {}
    for r in runs:
        if r.get("config_diff"):
            seen.setdefault((r["task"], r["algo"]), (r["config_diff"], []))[1].append(r["seed"])
    if not seen:
        return []
    lines = ["## Configurations", "", "Columns whose runs trained with other settings than their preset's defaults "
             "(`bmil algos`; a config saved before a field existed counts with the value it ran with):", "",
             "| task | algo | seeds | settings (the preset's default in brackets) |", "|---|---|---|---|"]
    for (task, algo), (diff, seeds) in sorted(seen.items()):
        text = ", ".join(f"`{k}={json.dumps(v)}` ({json.dumps(d)})" for k, (v, d) in diff.items())
        lines.append(f"| {task} | {algo} | {', '.join(map(str, sorted(seeds)))} | {text} |")
    return lines + [""]


def _steps(n: int) -> str:
    return f"{n / 1e6:g}M" if n >= 100_000 else f"{n / 1e3:g}k" if n >= 1000 else str(n)


def _split_budgets(runs: list[dict]) -> None:
    """Never pool runs of one algorithm on one task trained for different budgets: the longest
    keep the algorithm's name, shorter ones become their own column (``bmil @2M``)."""
    longest = defaultdict(int)
    for r in runs:
        if r["budget"] is not None:
            longest[(r["task"], r["algo"])] = max(longest[(r["task"], r["algo"])], r["budget"])
    for r in runs:
        if r["budget"] is not None and r["budget"] < longest[(r["task"], r["algo"])]:
            r["algo"] = f"{r['algo']} @{_steps(r['budget'])}"


def _own_dataset(config: dict) -> bool:
    """Whether a run trained on its task's default dataset (none given, or that very file)."""
    if not config.get("demos_path"):
        return True
    try:
        return Path(config["demos_path"]).resolve() == demos_path(config["task"]).resolve()
    except ValueError:  # a task this version does not know
        return False


def _finals(runs):
    """Each cell's finished summaries, by seed: the aggregate counts a cell's lowest seeds first."""
    by = defaultdict(list)
    for r in sorted(runs, key=lambda r: r["seed"]):
        if r["summary"] is not None:
            by[(r["task"], r["algo"])].append(r["summary"])
    return by


def _metrics(run: dict) -> dict | None:
    """A run's metrics.csv columns (read once), or None when it has none or cannot be read (named on stderr)."""
    if "metrics" not in run:
        path = metrics_file(run["dir"])
        run["metrics"] = None
        if path.exists():
            try:
                c = _read(path)
                if "agent_steps" not in c:
                    raise ValueError("no agent_steps column")
                run["metrics"] = c
            except (OSError, UnicodeDecodeError, csv.Error, TypeError, ValueError) as e:
                # a truncated last row reads as missing fields (None), hence TypeError
                _warn(f"{path}: unreadable metrics ({type(e).__name__}: {e}); its run's curves and "
                      f"discriminator statistics are left out")
    return run["metrics"]


def _eval_near(run: dict, budget: float):
    """A run's return at about ``budget`` agent steps: its final evaluation if it ran that long (or
    less), else the periodic evaluation (stochastic policy) nearest to the budget."""
    if run["summary"]["agent_steps"] <= budget:
        return run["summary"]["final_return_mean"]
    c = _metrics(run)
    if c is None:
        return None
    pts = [(abs(s - budget), v) for s, v in zip(c.get("agent_steps", []), c.get("eval_return_stochastic", []))
           if np.isfinite(v)]
    return min(pts)[1] if pts else None


def _equal_budget(runs, finals, tasks, algos) -> list[str]:
    """Each task's runs compared at the smallest budget among them (the paper's runs share one budget)."""
    lines = []
    for task in tasks:
        budgets = [x["agent_steps"] for (t, _), ss in finals.items() if t == task for x in ss]
        if len(set(budgets)) < 2:
            continue
        budget = min(budgets)
        cells = []
        for algo in algos:
            vals = [_eval_near(r, budget) for r in runs
                    if r["task"] == task and r["algo"] == algo and r["summary"] is not None]
            vals = [v for v in vals if v is not None]
            cells.append(f"{np.mean(vals):.1f}" if vals else "-")
        lines.append(f"| {task} | {budget} | " + " | ".join(cells) + " |")
    if not lines:
        return []
    return (["", "Where a task's runs have different budgets, all at the task's smallest budget: a run's final "
             "evaluation if that was its budget, else its periodic evaluation (stochastic policy, 10 episodes) "
             "nearest to it:", "",
             "| task | agent steps | " + " | ".join(algos) + " |", "|---|---|" + "---|" * len(algos)] + lines)


def _discriminator(runs, tasks, algos) -> list[str]:
    """How well each run's discriminator separates agent from expert at the end of training: a
    discriminator that is always right gives the policy a flat, uninformative reward."""
    cols = ("disc_acc_agent", "disc_acc_expert", "gail_reward", "policy_std")
    lines = []
    for task in tasks:
        for algo in algos:
            per_run = []
            for r in runs:
                if r["task"] != task or r["algo"] != algo or r["summary"] is None:
                    continue
                c = _metrics(r)
                if c is None or not all(k in c for k in cols):
                    continue
                n = len(c[cols[0]])
                tail = slice(n - max(1, n // 10), n)  # the last 10% of logged updates
                per_run.append([np.nanmean(c[k][tail]) for k in cols])
            if per_run:
                m = np.mean(per_run, axis=0)
                lines.append(f"| {task} | {algo} | {len(per_run)} | " + " | ".join(f"{v:.3f}" for v in m) + " |")
    if not lines:
        return []
    return (["", "The discriminator over the last 10% of each run's logged updates (mean over seeds): accuracy on "
             "agent and on expert samples, the policy's mean reward from D "
             "(-log(1 - D) with the default loss.reward_form), and the policy's action std:", "",
             "| task | algo | seeds | D accuracy, agent | D accuracy, expert | reward | policy std |",
             "|---|---|---|---|---|---|---|"] + lines)


def _curves(runs, tasks, algos, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for algo in algos:
            series = [finite_series(_metrics(r), "train_return") for r in runs if r["task"] == task and r["algo"] == algo]
            series = [x for x in series if x is not None]
            if series:
                band(ax, series, algo)
        ax.set(title=task, xlabel="agent steps", ylabel="training episodes' return (stochastic, smoothed)")
        if ax.get_legend_handles_labels()[0]:  # a task whose runs logged no training return has no lines
            ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "learning_curves.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _normalizable(finals, task) -> bool:
    """Dividing by the expert's return is a normalisation only when that return is positive
    (Pendulum's returns are negative: the ratio would read upside down)."""
    return all(x["expert_return"] > 0 for (t, _), ss in finals.items() if t == task for x in ss)


def interval_estimates(scores: dict, func, reps: int = 2000):
    """rliable's stratified-bootstrap point estimates and 95% intervals, from a fixed random stream so
    that the same runs rebuild the same figures.

    rliable 1.2's StratifiedBootstrap draws its resamples from NumPy's global stream
    (`np.random.choice` in `update_indices`), not from the `random_state` it is given, so the global
    stream is seeded afresh for each method (its interval then depends on its own scores only, not on
    which methods come before it) and the caller's state is put back after."""
    from rliable import library as rly

    saved = np.random.get_state()
    points, intervals = {}, {}
    try:
        for key, value in scores.items():
            np.random.seed(0)
            with warnings.catch_warnings():  # rliable hands arch a RandomState, which arch has deprecated
                warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
                p, i = rly.get_interval_estimates({key: value}, func, reps=reps, random_state=np.random.RandomState(0))
            points.update(p)
            intervals.update(i)
    finally:
        np.random.set_state(saved)
    return points, intervals


def shared_block(scores: dict, tasks: list) -> tuple | None:
    """The block of methods x tasks an aggregate over tasks is taken on: the same tasks for every
    method in it, each method with as many runs as it has on the fewest of them.

    `scores[method][task]` lists a method's runs' scores (methods in the order wanted, `tasks` in the
    order wanted). The block is the largest (methods x tasks, then methods) among the task sets some
    group of methods shares, so a method that has started on one task only is left out rather than
    shrinking the aggregate to that task. It is sought first among the tasks where a method has two
    runs or more, since rliable's bootstrap is stratified by task and has nothing to resample in one;
    only where no such block holds 3 runs of a method does it take tasks with one run (shown without
    intervals). Returns (tasks, methods, runs per task of each, 2 or 1), or None where no method has
    3 runs on shared tasks."""
    ran = {a: [t for t in tasks if len(scores[a].get(t, ()))] for a in scores}
    best = None
    for min_runs in (2, 1):
        have = {a: [t for t in ts if len(scores[a][t]) >= min_runs] for a, ts in ran.items()}
        have = {a: ts for a, ts in have.items() if ts}
        # every task set some group of methods shares (2^methods groups); sorted, so ties break alike
        groups = (g for k in range(1, len(have) + 1) for g in itertools.combinations(have, k))
        for candidate in sorted({tuple(t for t in tasks if all(t in have[a] for a in g)) for g in groups} - {()}):
            seeds = {a: min(len(scores[a][t]) for t in candidate) for a in have if all(t in have[a] for t in candidate)}
            members = [a for a in seeds if seeds[a] * len(candidate) >= 3]
            key = (len(members) * len(candidate), len(members))
            if members and (best is None or key > best[0]):
                best = (key, list(candidate), members, {a: seeds[a] for a in members}, min_runs)
        if best is not None:
            return tuple(best[1:])
    return None


def every_task_block(scores: dict, tasks: list, block: tuple) -> tuple | None:
    """Where `block` (from `shared_block`) leaves out a task on which one of its methods has two or more
    runs: the block over its tasks and all such tasks, of its methods with two or more runs on each, so
    that an aggregate does not look better or worse only because a late method's missing runs took a
    task out of it. None where `block` leaves out no such task or none of its methods has runs on each."""
    members = block[1]
    every = [t for t in tasks if t in block[0] or any(len(scores[a].get(t, ())) >= 2 for a in members)]
    complete = {a: scores[a] for a in members if all(len(scores[a].get(t, ())) >= 2 for t in every)}
    if set(every) <= set(block[0]) or not complete:
        return None
    return shared_block(complete, every)


def uncounted(scores: dict, tasks: list, per_task: dict) -> list[str]:
    """"method n" for each method of a `shared_block` block with n finished runs on its tasks that the
    aggregate does not count: rliable scores a runs x tasks matrix, so runs beyond a method's fewest wait."""
    return [f"{a} {n}" for a in per_task if (n := sum(len(scores[a][t]) - per_task[a] for t in tasks))]


def _aggregate(finals, tasks, algos, out: Path):
    """rliable interval estimates of expert-normalized final scores over the tasks of `shared_block`."""
    tasks = [t for t in tasks if _normalizable(finals, t)]
    scores = {a: {t: [x["final_return_mean"] / x["expert_return"] for x in finals.get((t, a), [])] for t in tasks}
              for a in algos}
    block = shared_block(scores, tasks)
    if block is None:
        return None
    full = every_task_block(scores, tasks, block)
    tasks, members, per_task, min_runs = block
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import metrics, plot_utils

    funcs = {"IQM": metrics.aggregate_iqm, "Mean": metrics.aggregate_mean, "Median": metrics.aggregate_median}

    def estimates(tasks, members, per_task):
        score = {a: np.array([scores[a][t][:per_task[a]] for t in tasks]).T for a in members}  # (runs, tasks)
        return interval_estimates(score, lambda x: np.array([f(x) for f in funcs.values()]))

    def table(points, cis, members):
        return {a: {m: (float(points[a][i]), float(cis[a][0][i]), float(cis[a][1][i])) for i, m in enumerate(funcs)}
                for a in members}

    points, cis = estimates(tasks, members, per_task)
    # rliable would draw a zero-width bar for one run per task; the label says why there is none
    label = {a: a if per_task[a] > 1 else f"{a} (no interval)" for a in members}
    fig, _ = plot_utils.plot_interval_estimates({label[a]: points[a] for a in members},
                                                {label[a]: cis[a] for a in members}, metric_names=list(funcs),
                                                algorithms=[label[a] for a in members],
                                                xlabel="expert-normalized score", max_ticks=3, subfigure_width=4.0,
                                                row_height=0.6, xlabel_y_coordinate=-0.5)
    path = out / "aggregate.png"
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)
    left = [a for a in algos if a not in members and any(len(v) for v in scores[a].values())]
    if full is not None:
        full_tasks, full_members, full_per_task, _ = full
        full = (table(*estimates(full_tasks, full_members, full_per_task), full_members), full_per_task, full_tasks,
                [a for a in members if a not in full_members], uncounted(scores, full_tasks, full_per_task))
    return (table(points, cis, members), per_task, path, tasks, min_runs, left, uncounted(scores, tasks, per_task),
            full)


def interval_text(lo: float, hi: float, runs_per_task: int) -> str:
    """A 95% interval as a table shows it. The bootstrap is stratified by task, so with one run per task
    every resample is the original and the interval would read [p, p]: a certainty it does not have."""
    return "(no interval: one run per task)" if runs_per_task < 2 else f"[{lo:.2f}, {hi:.2f}]"


def write_report(paths: list[str | Path], out: str | Path, commit: str | None = None) -> Path:
    out = Path(out)
    commit = commit or git_commit()
    runs, missing = collect(paths)  # before anything is written: a wrong folder is an error
    out.mkdir(parents=True, exist_ok=True)
    finals = _finals(runs)
    tasks = sorted({r["task"] for r in runs})
    algos = sorted({r["algo"] for r in runs}, key=lambda a: (a != "bmil", a))
    lines = ["# bmil report", "", f"Made by `bmil report {' '.join(map(str, paths))} --out {out}` at commit {commit}.",
             "", f"{len(runs)} runs found, {sum(r['summary'] is not None for r in runs)} finished.", ""]
    if missing:
        lines += ["## Missing or unfinished runs", ""] + [f"- {m}" for m in missing] + [""]
    lines += _datasets(runs)
    lines += _configs(runs)
    lines += ["## Final returns", "",
              "Mean +- std (sample std) over seeds of each run's final evaluation (stochastic policy, true task return); "
              "in brackets the paper's number (10M paper timesteps = 7.5M agent steps; 5 seeds). "
              "Agent steps are each run's own budget.", ""]
    lines += ["| task | " + " | ".join(algos) + " |", "|---|" + "---|" * len(algos)]
    for task in tasks:
        cells = []
        for algo in algos:
            s = finals.get((task, algo), [])
            pv = paper_value(task, algo)
            paper = f" ({pv})" if pv is not None else ""
            if s:
                v = np.array([x["final_return_mean"] for x in s])
                steps = int(np.mean([x["agent_steps"] for x in s]))
                spread = f" +- {v.std(ddof=1):.1f}" if len(s) > 1 else ""  # as the paper tables
                cells.append(f"{v.mean():.1f}{spread}{paper} [{len(s)} seed{'s' if len(s) > 1 else ''}, {steps} steps]")
            else:
                cells.append(f"-{paper}")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    lines += _equal_budget(runs, finals, tasks, algos)
    lines += ["", "The paper's own metric, the stochastic policy's return averaged over the last finished training "
              "episodes (`train_return_last10`), and the deterministic policy's evaluation. On tasks whose episodes "
              "can end early, the last *finished* training episodes over-represent failures (a failed episode "
              "finishes sooner), so that column reads lower than the evaluations, which run fixed seeded episodes:",
              "",
              "| task | algo | seeds | training episodes (last 10) | deterministic evaluation |", "|---|---|---|---|---|"]
    for task in tasks:
        for algo in algos:
            s = finals.get((task, algo), [])
            if s:
                tr = np.array([x["train_return_last10"] for x in s if x.get("train_return_last10") is not None])
                de = np.array([x["final_return_deterministic_mean"] for x in s])
                lines.append(f"| {task} | {algo} | {len(s)} | {tr.mean():.1f} | {de.mean():.1f} |" if len(tr) else
                             f"| {task} | {algo} | {len(s)} | - | {de.mean():.1f} |")
    lines += ["", "Normalized by the expert's return (the demonstrations' mean return):", "",
              "| task | " + " | ".join(algos) + " |", "|---|" + "---|" * len(algos)]
    for task in tasks:
        cells = []
        for algo in algos:
            s = finals.get((task, algo), [])
            ok = s and _normalizable(finals, task)
            cells.append(f"{np.mean([x['final_return_mean'] / x['expert_return'] for x in s]):.3f}" if ok else
                         "n/a (expert return <= 0)" if s else "-")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    lines += _discriminator(runs, tasks, algos)
    if tasks:
        curves = _curves(runs, tasks, algos, out)
        lines += ["", "## Learning curves", "", "Mean (line) and std (band) over seeds of the training-episode return.",
                  "", f"![learning curves]({curves.name})", ""]
    aggregate = _aggregate(finals, tasks, algos, out)
    lines += ["## Aggregate over tasks", ""]
    if aggregate is None:
        lines += ["Skipped: the aggregate needs at least 3 runs of a method on the tasks it shares with the others.",
                  ""]
    else:
        rows, per_task, agg, shared, min_runs, left, cut, full = aggregate

        def table(rows, per_task):
            return ["| algo | runs per task | IQM | Mean | Median |", "|---|---|---|---|---|"] + [
                f"| {a} | {per_task[a]} | " + " | ".join(f"{p:.2f} {interval_text(lo, hi, per_task[a])}"
                                                      for p, lo, hi in m.values()) + " |" for a, m in rows.items()]

        lines += [f"Expert-normalized final scores over the {len(shared)} task{'s' if len(shared) > 1 else ''} where "
                  f"{', '.join(rows)} {'all have' if len(rows) > 1 else 'has'} {'two or more ' if min_runs > 1 else ''}"
                  f"runs ({', '.join(shared)}), each method with as many runs per task as its fewest on them, with 95% "
                  "stratified-bootstrap confidence intervals (rliable; none where a method has one run per task).", ""]
        lines += table(rows, per_task)
        if cut:
            lines += ["", f"Runs not counted here: {', '.join(cut)}."]
        if left:
            lines += ["", f"Left out, with too few runs on those tasks: {', '.join(left)}."]
        if full is not None:
            full_rows, full_per_task, full_tasks, dropped, full_cut = full
            lines += ["", f"The same over all {len(full_tasks)} tasks where one of these methods has two or more runs "
                      f"({', '.join(full_tasks)}), for those with two or more runs on each ({', '.join(dropped)} "
                      "left out):", ""] + table(full_rows, full_per_task)
            if full_cut:
                lines += ["", f"Runs not counted here: {', '.join(full_cut)}."]
        lines += ["", f"![aggregate]({agg.name})", ""]
    probes = [r for r in runs if r["probe"] is not None]
    if probes:
        lines += ["## Belief probes", "", "R^2 of a ridge regression from the policy's input (belief, or observation "
                  "for feed-forward agents) to the hidden part of the state, on held-out episodes (`bmil probe`).", "",
                  "| task | algo | seed | source | R^2 overall |", "|---|---|---|---|---|"]
        for r in sorted(probes, key=lambda r: (r["task"], r["algo"], r["seed"])):
            p = r["probe"]
            lines.append(f"| {r['task']} | {r['algo']} | {r['seed']} | {p['source']} | {p['r2_overall']:.3f} |")
        lines.append("")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
