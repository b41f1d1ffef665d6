"""`bmil report --paper-tables` on a grid of made-up finished runs whose figures are known."""

import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread
from rliable import metrics

from bmil.algos.presets import make_config
from bmil.cli import main
from bmil.experiments.paper_tables import write_paper_tables
from bmil.experiments.report import interval_estimates, write_report

PAPER = 7_500_000


def _run(root, algo, task, seed, last1pct, *, expert=3356.0, budget=PAPER, acc=(0.8, 0.85), change=None):
    """A finished run folder: config, summary and a metrics log whose D accuracies are constant. Its
    hours are 1 + seed, so a cell of seeds 0-2 averages 2.00 and one of seeds 0-1, 1.50."""
    d = root / algo / task / f"seed{seed}"
    d.mkdir(parents=True)
    cfg = make_config(algo, task, seed, timesteps=budget)
    if change:
        change(cfg)
    (d / "config.json").write_text(json.dumps({"config": cfg.to_dict(), "commit": "abc"}))
    (d / "summary.json").write_text(json.dumps({
        "algo": algo, "task": task, "seed": seed, "agent_steps": budget, "final_return_mean": last1pct + 10,
        "final_return_std": 5.0, "eval_episodes": 50, "final_return_deterministic_mean": last1pct,
        "expert_return": expert, "paper_return_last1pct": last1pct, "train_seconds": 3600.0 * (1 + seed)}))
    steps = np.linspace(budget / 30, budget, 30).astype(int)
    rows = ["agent_steps,paper_return,disc_acc_agent,disc_acc_expert,policy_std,gail_reward,eval_return_stochastic"]
    rows += [f"{s},{last1pct * (i + 1) / 30:.1f},{acc[0]},{acc[1]},0.3,0.4,{last1pct * (i + 1) / 30 if i % 5 == 4 else ''}"
             for i, s in enumerate(steps)]
    (d / "metrics.csv").write_text("\n".join(rows) + "\n")
    return d


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    root = tmp_path_factory.mktemp("grid")
    for seed, v in enumerate((2000, 2200, 2400)):
        _run(root, "bmil", "Hopper-P", seed, v, acc=(0.97, 0.99) if seed == 2 else (0.8, 0.85))
    for seed, v in enumerate((2500, 2700, 2600)):
        _run(root, "gail-rf", "Hopper-P", seed, v)
    for seed, v in enumerate((100, 150, 200)):
        _run(root, "gail", "Hopper-P", seed, v)
    for seed, v in enumerate((9300, 9310)):
        _run(root, "bmil", "InvertedDoublePendulum-P", seed, v, expert=9360.0)
    # neither belongs in the paper's tables: a shorter budget, and a changed hyperparameter
    _run(root / "short", "bmil", "Hopper-P", 5, 100, budget=1_000_000)
    _run(root / "changed", "bmil", "InvertedDoublePendulum-P", 7, 5.0, change=lambda c: setattr(c.loss, "reg_coef", 0.5))
    out = root / "tables"
    assert main(["report", str(root), "--out", str(out), "--paper-tables"]) == 0
    return (out / "paper-tables.md").read_text(), out, root


def test_cells_give_mean_std_the_paper_and_the_gap_in_seed_stds(tables):
    text = tables[0]
    # Table 2, paper's metric: GAIL-RR (none), GAIL-RF 2600 +- 100 against 2164, BMIL 2200 +- 200 against 2665
    assert "| Hopper | - (955) | 2600 +- 100 (2164, +4.4 sd) [n=3] | 2200 +- 200 (2665 +- 70, -2.3 sd) [n=3] |" in text
    # Table 1 with the expert column (the datasets' mean return beside the paper's expert level)
    assert "| Hopper | 150 +- 50 (157, -0.1 sd) [n=3] | - (517) | 2200 +- 200 (2665 +- 70, -2.3 sd) [n=3] | 3356 (3200) |" \
        in text
    # the final-evaluation tables read final_return_mean (each run's last-1% figure + 10 here)
    assert "| Hopper | - (955) | 2610 +- 100 (2164, +4.5 sd) [n=3] | 2210 +- 200 (2665 +- 70, -2.3 sd) [n=3] |" in text
    # the changed-config and short runs are left out, so InvertedDoublePendulum has its two plain seeds only;
    # their std of 7 is below the paper's 134, so the gap is (9305 - 9104) / 134, not / 7 (+28.4 sd)
    assert "9305 +- 7 (9104 +- 134, +1.5 sd) [n=2]" in text
    assert "13 finished runs; 11 of them at the paper's budget" in text


def test_runs_off_the_paper_budget_or_defaults_are_named_and_left_out(tables):
    text = tables[0]
    left = text.split("## Runs left out of the tables")[1]
    assert "bmil / Hopper-P / seed 5 (" in left and "1000000 agent steps, not 7500000" in left
    assert "bmil / InvertedDoublePendulum-P / seed 7 (" in left and "settings differ from the preset's: loss.reg_coef" in left


def test_expert_normalized_order_and_aggregate(tables):
    text = tables[0]
    assert "| Hopper | 0.66 (0.83) | 0.77 (0.68) | - (0.30) | 0.04 (0.05) | - (0.16) |" in text
    assert "| Inv.DoublePend. | 0.99 (0.98) |" in text
    # the order checked pair by pair where both have runs: GAIL-RF above BMIL breaks it on Hopper
    assert "| Hopper | no: gail-rf >= bmil | gail-rf 2600 > bmil 2200 > gail 150 | gail-stack |" in text
    # IQM over Hopper's 3 seeds (3 values: nothing trimmed, so the mean) for the methods that have it
    agg = text.split("## Aggregate")[1].split("##")[0]
    assert "Over the 1 task bmil, gail-rf, gail all have two or more runs on (Hopper):" in agg
    assert "| bmil | 3 | 0.66 |" in agg and "| gail | 3 | 0.04 |" in agg


def test_gaps_name_the_task_the_reasons_and_each_runs_discriminator(tables):
    text, out = tables[:2]
    gaps = text.split("## Gaps to explain")[1].split("## Learning curves")[0]
    assert "**Hopper**: BMIL's expert-normalized score 0.66 is 0.18 below the paper's 0.83; gail-rf is not below bmil." \
        in gaps
    assert "Inv.DoublePend." not in gaps  # 0.99 against the paper's 0.98
    rows = [l for l in gaps.splitlines() if l.startswith("| bmil |") or l.startswith("| gail-rf |")]
    assert len(rows) == 6  # three seeds of each method of the failing pair
    assert "| bmil | 2 | 2400 | 2410 +- 5 (50) | 0.97 / 0.99 | 1.00 | 0.30 |" in gaps  # saturated all along
    assert "| bmil | 0 | 2000 | 2010 +- 5 (50) | 0.80 / 0.85 | 0.00 | 0.30 |" in gaps
    assert imread(out / "paper_curves.png").shape[:2] == (720, 1350)  # the six panels' figure, 15 x 8 in at 90 dpi


def test_compute_gives_hours_per_cell_and_what_two_more_seeds_would_take(tables):
    compute = tables[0].split("## Compute")[1].split("##")[0]
    assert "| Hopper | 2.00 [n=3] | 2.00 [n=3] | - | 2.00 [n=3] | - |" in compute
    assert "| Inv.DoublePend. | 1.50 [n=2] | - | - | - | - |" in compute
    # 3 Hopper cells of 1 + 2 + 3 hours and InvertedDoublePendulum's 1 + 2; two more seeds at each cell's
    # mean: 2 * (3 * 2.00 + 1.50); the left-out runs count in neither
    assert "The 11 timed runs took 21.0 run-hours." in compute
    assert "about 15 run-hours at these means; the 26 cells without timed runs are not counted." in compute


def test_a_method_started_on_one_task_is_left_out_of_the_aggregate_not_shrinking_it(tmp_path):
    for algo, values in (("bmil", (2000, 2200, 2400)), ("gail", (100, 150, 200))):
        for seed, v in enumerate(values):
            _run(tmp_path, algo, "Hopper-P", seed, v)
            _run(tmp_path, algo, "InvertedDoublePendulum-P", seed, v * 4, expert=9360.0)
    _run(tmp_path, "gail-rr", "InvertedDoublePendulum-P", 0, 8800, expert=9360.0)
    text = write_paper_tables([tmp_path], tmp_path / "tables", "cmd").read_text()
    agg = text.split("## Aggregate")[1].split("## The paper's order")[0]
    assert "Over the 2 tasks bmil, gail all have two or more runs on (Inv.DoublePend., Hopper):" in agg
    assert "| bmil | 3 |" in agg and "| gail | 3 |" in agg and "| gail-rr |" not in agg
    assert "Left out, with too few runs on those tasks to share the aggregate: gail-rr (runs on Inv.DoublePend.)." in agg


def test_the_aggregate_prefers_fewer_tasks_with_two_seeds_to_more_with_one(tmp_path):
    """A sixth task with one seed per method would leave every interval empty; the block keeps the
    five tasks with two seeds until the sixth has two as well."""
    tasks = ("InvertedDoublePendulum-P", "Hopper-P", "Walker2d-P", "HalfCheetah-P", "Ant-P")
    for algo in ("bmil", "gail"):
        for task in tasks:
            for seed in (0, 1):
                _run(tmp_path, algo, task, seed, 1000 + 100 * seed)
        _run(tmp_path, algo, "Humanoid-P", 0, 1000)
    agg = write_paper_tables([tmp_path], tmp_path / "tables", "cmd").read_text().split("## Aggregate")[1]
    assert "Over the 5 tasks bmil, gail all have two or more runs on (" in agg and "Humanoid" not in agg.split(":")[0]
    assert "| bmil | 2 |" in agg and "| gail | 2 |" in agg and "no interval" not in agg
    for algo in ("bmil", "gail"):
        _run(tmp_path, algo, "Humanoid-P", 1, 1100)
    agg = write_paper_tables([tmp_path], tmp_path / "tables2", "cmd").read_text().split("## Aggregate")[1]
    assert "Over the 6 tasks bmil, gail all have two or more runs on (" in agg
    assert "runs not counted" not in agg and "The same on every task" not in agg
    # a third seed on one task waits for the others: not counted, and said so
    _run(tmp_path, "bmil", "Hopper-P", 2, 5000)
    agg3 = write_paper_tables([tmp_path], tmp_path / "tables3", "cmd").read_text().split("## Aggregate")[1]
    assert "| bmil | 2 |" in agg3 and "lowest seeds first; runs not counted here: bmil 1." in agg3
    row = lambda text: next(line for line in text.splitlines() if line.startswith("| bmil | 2 |"))
    assert row(agg3) == row(agg)
    rep = write_report([tmp_path], tmp_path / "report").read_text().split("## Aggregate over tasks")[1]
    assert "Runs not counted here: bmil 1." in rep


def test_the_aggregates_count_the_lowest_seeds_not_the_first_folders(tmp_path):
    """seed10's and seed11's folders sort before seed2's; both aggregates count seeds 2 and 10."""
    for root, seeds in ((tmp_path / "all", (2, 10, 11)), (tmp_path / "low", (2, 10))):
        for seed, v in zip(seeds, (1000, 2000, 3000)):
            _run(root, "bmil", "Hopper-P", seed, v)
        for seed in (0, 1):
            _run(root, "bmil", "Walker2d-P", seed, 2500 + 100 * seed)
    line = lambda text, head: next(x for x in text.split(head)[1].splitlines() if x.startswith("| bmil | 2 |"))
    for write, head in ((lambda r, o: write_report([r], o), "## Aggregate over tasks"),
                        (lambda r, o: write_paper_tables([r], o, "cmd"), "## Aggregate")):
        got = write(tmp_path / "all", tmp_path / "out-all").read_text()
        assert "runs not counted here: bmil 1." in got.lower()
        assert line(got, head) == line(write(tmp_path / "low", tmp_path / "out-low").read_text(), head)


def test_the_aggregate_finds_the_tasks_a_group_of_methods_shares(tmp_path):
    """No method's own task set is shared by the others, but the three share two tasks."""
    for algo, third in (("bmil", "Walker2d-P"), ("gail-rf", "Ant-P"), ("gail", "HalfCheetah-P")):
        for task in ("InvertedDoublePendulum-P", "Hopper-P", third):
            for seed in (0, 1):
                _run(tmp_path, algo, task, seed, 1000 + 100 * seed)
    _run(tmp_path, "gail-rr", "Humanoid-P", 0, 1000)
    agg = write_paper_tables([tmp_path], tmp_path / "tables", "cmd").read_text().split("## Aggregate")[1]
    assert "Over the 2 tasks bmil, gail-rf, gail all have two or more runs on (Inv.DoublePend., Hopper):" in agg
    assert "gail-rr (runs on Humanoid)." in agg and "The same on every task" not in agg  # no method has all four


def test_bootstrap_intervals_do_not_depend_on_numpys_global_stream():
    """rliable resamples from NumPy's global stream; the report's intervals must not move with it."""
    scores = {"a": np.random.default_rng(1).random((3, 5)), "b": np.random.default_rng(2).random((2, 5))}
    iqm = lambda x: np.array([metrics.aggregate_iqm(x)])
    got = []
    for seed in (1, 2):
        np.random.seed(seed)
        _, cis = interval_estimates(scores, iqm, reps=500)
        got.append({k: v.ravel().tolist() for k, v in cis.items()})
        assert np.random.randint(1 << 30) == np.random.RandomState(seed).randint(1 << 30)  # caller's stream kept
    assert got[0] == got[1]
    # a method's interval is its own: the same without the method before it
    _, alone = interval_estimates({"b": scores["b"]}, iqm, reps=500)
    assert alone["b"].ravel().tolist() == got[0]["b"]


def test_a_block_without_a_task_comes_with_the_aggregate_over_every_task(tmp_path):
    """Five tasks with three methods outweigh six with two: the first table then leaves out the task
    the late method has not reached, and a second one covers all six for the two that have it."""
    tasks = ("InvertedDoublePendulum-P", "Hopper-P", "Walker2d-P", "HalfCheetah-P", "Ant-P", "Humanoid-P")
    for task in tasks:
        for seed in (0, 1, 2):
            _run(tmp_path, "bmil", task, seed, 3000 if task == "Humanoid-P" else 1000 + 100 * seed)
            _run(tmp_path, "gail", task, seed, 300)
        if task != "Humanoid-P":
            for seed in (0, 1):
                _run(tmp_path, "gail-rr", task, seed, 200)
    agg = write_paper_tables([tmp_path], tmp_path / "tables", "cmd").read_text().split("## Aggregate")[1]
    first, second = agg.split("## ")[0].split("The same on every task")
    assert "Over the 5 tasks bmil, gail-rr, gail all have two or more runs on (" in first
    assert "Humanoid" not in first and "| gail-rr | 2 |" in first
    assert "(gail-rr left out):" in second and "| gail-rr |" not in second
    assert "Over the 6 tasks bmil, gail all have two or more runs on (" in second and "Humanoid" in second
    # bmil's IQM on each: its Humanoid-P seeds (3000) are trimmed, but they move the middle half up
    bmil = np.array([[1000 + 100 * s] * 5 + [3000] for s in (0, 1, 2)]) / 3356.0  # (seeds, tasks); 3356 is _run's expert return
    assert f"| bmil | 3 | {metrics.aggregate_iqm(bmil[:, :5]):.2f} |" in first  # 0.33
    assert f"| bmil | 3 | {metrics.aggregate_iqm(bmil):.2f} |" in second  # 0.34
    rep = write_report([tmp_path], tmp_path / "report").read_text().split("## Aggregate over tasks")[1]
    first, second = rep.split("![aggregate]")[0].split("The same over all 6 tasks where one of these methods has two or more runs (")
    assert "over the 5 tasks where bmil, gail, gail-rr all have two or more runs" in first
    assert "(gail-rr left out):" in second and "| gail-rr |" not in second
    assert "| bmil | 3 |" in second and "| gail | 3 |" in second


def test_one_run_per_task_gets_no_interval_in_either_aggregate(tmp_path):
    """The bootstrap is stratified by task: with one run per task it has nothing to resample, and
    an interval [p, p] would claim a certainty the runs do not give."""
    grid, only = tmp_path / "grid", tmp_path / "one-seed"
    for task in ("InvertedDoublePendulum-P", "Hopper-P", "Walker2d-P"):
        for seed, v in enumerate((2000, 2200, 2400)):
            _run(grid, "bmil", task, seed, v)
        _run(grid, "gail", task, 0, 300)
        _run(only, "gail", task, 0, 300)
    # paper-tables: a method with one run per task does not join a block whose others have an interval
    agg = write_paper_tables([grid], tmp_path / "tables", "cmd").read_text().split("## Aggregate")[1].split("\n## ")[0]
    lo, hi = (float(x) for x in agg.split("| bmil | 3 | 0.66 | [")[1].split("]")[0].split(", "))
    assert lo < 0.66 < hi
    assert "| gail |" not in agg and "Left out, with too few runs on those tasks to share the aggregate: gail" in agg
    # ... and where no method has two, the block is shown without intervals
    agg = write_paper_tables([only], tmp_path / "tables-one", "cmd").read_text().split("## Aggregate")[1]
    assert "| gail | 1 | 0.09 | (no interval: one run per task) |" in agg
    # report.md's aggregate takes the same block: bmil with its intervals, gail named and left out
    rep = write_report([grid], tmp_path / "report").read_text().split("## Aggregate over tasks")[1]
    bmil = next(line for line in rep.splitlines() if line.startswith("| bmil | 3 | "))
    assert bmil.count(" [") == 3 and "| gail |" not in rep
    assert "Left out, with too few runs on those tasks: gail." in rep
    # ... and with one run per task, every column says it has no interval
    rep = write_report([only], tmp_path / "report-one").read_text().split("## Aggregate over tasks")[1]
    gail = next(line for line in rep.splitlines() if line.startswith("| gail | 1 | "))
    assert gail.count("(no interval: one run per task)") == 3 and "[" not in gail


def test_both_aggregates_take_the_same_tasks_and_runs(tmp_path):
    """report.md and paper-tables.md aggregate the same block: a method started on a fourth task
    does not pull the others down to one run per task in either."""
    for task in ("InvertedDoublePendulum-P", "Hopper-P", "Walker2d-P"):
        for algo, base in (("bmil", 2000), ("gail-rf", 1800)):
            for seed in (0, 1):
                _run(tmp_path, algo, task, seed, base + 200 * seed)
    _run(tmp_path, "bmil", "Ant-P", 0, 900)
    _run(tmp_path, "gail-rr", "Hopper-P", 0, 500)
    tables = write_paper_tables([tmp_path], tmp_path / "tables", "cmd").read_text().split("## Aggregate")[1]
    rep = write_report([tmp_path], tmp_path / "report").read_text().split("## Aggregate over tasks")[1]
    assert "Over the 3 tasks bmil, gail-rf all have two or more runs on (Inv.DoublePend., Hopper, Walker):" in tables
    assert ("over the 3 tasks where bmil, gail-rf all have two or more runs "
            "(Hopper-P, InvertedDoublePendulum-P, Walker2d-P)") in rep
    assert "Left out, with too few runs on those tasks: gail-rr." in rep
    # two runs per task each: intervals in both, none of them empty
    bmil = next(line for line in rep.splitlines() if line.startswith("| bmil | 2 | "))
    assert bmil.count(" [") == 3 and "no interval" not in bmil
    assert "| bmil | 2 | " in tables and "no interval" not in tables


def test_aggregate_intervals_are_rebuilt_alike(tables):
    text, _, root = tables
    again = write_paper_tables([root], root / "again", "cmd").read_text()
    section = lambda t: t.split("## Aggregate")[1].split("## The paper's order")[0]
    assert section(again) == section(text)
    lo, hi = (float(x) for x in section(text).split("| bmil | 3 | 0.66 | [")[1].split("]")[0].split(", "))
    assert lo < 0.66 < hi  # three different seeds: a real interval around the point estimate


def test_each_run_is_judged_on_its_own_budget_settings_dataset_and_seed(tmp_path, capsys):
    """A longer run beside paper-budget runs leaves them in the table (report.md's columns name the
    longest budget plainly); unreadable settings, a second dataset and a seed with two different
    results keep a run out; a copy of a run counts once."""
    for seed, v in enumerate((2000, 2400, 2000)):
        _run(tmp_path / "grid", "bmil", "Hopper-P", seed, v)
    _run(tmp_path / "longer", "bmil", "Hopper-P", 3, 9000, budget=10_000_000)
    other = _run(tmp_path / "other", "bmil", "Hopper-P", 0, 5000)  # seed 0 again, with other results
    copy = _run(tmp_path / "xcopy", "bmil", "Hopper-P", 1, 2400)  # seed 1 again, the same results
    odd = _run(tmp_path / "odd", "bmil", "Hopper-P", 4, 5000)
    top = json.loads((odd / "config.json").read_text())
    top["config"]["loss"]["no_such_field"] = 1  # a config this version cannot read
    (odd / "config.json").write_text(json.dumps(top))
    for seed, (v, sha) in enumerate(((2500, "a" * 64), (2700, "b" * 64))):
        d = _run(tmp_path / "grid", "gail-rf", "Hopper-P", seed, v)
        top = json.loads((d / "config.json").read_text())
        top["demos_sha256"] = sha
        (d / "config.json").write_text(json.dumps(top))
    _run(tmp_path / "grid", "gail", "Hopper-P", 0, 2300)  # above BMIL: the order fails without GAIL-RF in it
    text = write_paper_tables([tmp_path], tmp_path / "out", "cmd").read_text()
    assert "| Hopper | - (955) | - (2164) | 2200 +- 283 (2665 +- 70, -1.6 sd) [n=2] |" in text
    left = text.split("## Runs left out of the tables")[1]
    assert "seed 3 (" in left and "10000000 agent steps, not 7500000" in left
    assert left.count("seed 0 has 2 folders with different results; none is counted") == 2
    shown = lambda p: str(p).removeprefix(f"{Path.cwd()}/")  # folders under the working directory are shown relative
    assert f"seed 1 ({shown(copy)}): the same results as {shown(tmp_path / 'grid')}" in left and shown(other) in left
    assert f"seed 4 ({shown(odd)}): its config.json cannot be read by this version" in left
    assert left.count("the cell's runs trained on 2 different datasets") == 2
    assert "| Hopper | no: gail >= bmil | gail 2300 > bmil 2200 | gail-rf, gail-stack |" in text
    assert "Not enough finished runs for the aggregate (at least 3 runs per method on the shared tasks)." in text


def test_a_gap_run_with_unreadable_metrics_shows_its_summary_and_is_named(tmp_path, capsys):
    for seed, v in enumerate((2000, 2200)):
        d = _run(tmp_path, "bmil", "Hopper-P", seed, v)
    (d / "metrics.csv").write_text("")  # seed 1's log lost: no header, no rows
    text = write_paper_tables([tmp_path], tmp_path / "out", "cmd").read_text()
    gaps = text.split("## Gaps to explain")[1].split("## Learning curves")[0]
    assert "| bmil | 1 | 2200 | 2210 +- 5 (50) | - / - | - | - | [-, -] |" in gaps  # the summary's figures only
    assert "| bmil | 0 | 2000 | 2010 +- 5 (50) | 0.80 / 0.85 | 0.00 | 0.30 |" in gaps
    assert f"warning: {d}: unreadable metrics (KeyError); its row shows the summary only" in capsys.readouterr().err


def test_both_files_name_the_commit_read_before_the_report_wrote_anything(tmp_path, monkeypatch):
    """The report's own files make a checkout dirty: the commit both headers give is the one read
    before the first was written (a fake git that turns dirty after its first answer)."""
    import bmil.experiments.cli as cli
    import bmil.experiments.paper_tables as pt
    import bmil.experiments.report as rp
    import bmil.utils.io as io

    calls = []

    def fake_commit():
        calls.append(1)
        return "c0ffee" if len(calls) == 1 else "c0ffee-dirty"

    for mod in (io, cli, rp, pt):
        monkeypatch.setattr(mod, "git_commit", fake_commit)
    _run(tmp_path / "grid", "bmil", "Hopper-P", 0, 2000)
    assert main(["report", str(tmp_path / "grid"), "--out", str(tmp_path / "out"), "--paper-tables"]) == 0
    for name in ("report.md", "paper-tables.md"):
        text = (tmp_path / "out" / name).read_text()
        assert "at commit c0ffee" in text and "dirty" not in text, name
