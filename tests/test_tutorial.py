"""docs/your-task.md on a tiny budget, through the CLI: an expert on Pendulum-v1, its demonstrations, a sweep of
bmil and gail on a user's ``module:EnvId`` task (the tutorial's own ``my_pkg/envs.py``, read from the tutorial),
then eval, probe and report on the runs, and the Python route. It checks what each step writes, not learning."""

import json
import os
import re
from pathlib import Path

import pytest

from bmil.cli import main
from bmil.utils.io import read_json

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "your-task.md"
BASE = "my_pkg.envs:MyPendulum-v0"
TASK = f"{BASE}[-theta_dot]"


def user_package(where: Path) -> Path:
    """The tutorial's ``my_pkg/envs.py``, written under ``where``."""
    m = re.search(r"```python\n(# my_pkg/envs\.py\n.*?)```", DOC.read_text(), re.S)
    assert m, "docs/your-task.md shows my_pkg/envs.py in a python block whose first line is '# my_pkg/envs.py'"
    (where / "my_pkg").mkdir(parents=True)
    (where / "my_pkg" / "__init__.py").write_text("")
    (where / "my_pkg" / "envs.py").write_text(m.group(1))
    return where


def bmil(capsys, *args) -> str:
    """`bmil ARGS` in this process; its stdout."""
    capsys.readouterr()
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    assert rc == 0, f"bmil {' '.join(map(str, args))} exited {rc}:\n{out}\n{err}"
    return out


@pytest.mark.slow
def test_tutorial_path(tmp_path, monkeypatch, capsys):
    # my_pkg importable here (sys.path) and in every bmil process the sweep starts (PYTHONPATH)
    user = user_package(tmp_path / "user")
    monkeypatch.syspath_prepend(str(user))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(user), str(ROOT), os.environ.get("PYTHONPATH", "")]))

    # the expert, on the full observation; a budget shorter than one evaluation still leaves its policy
    expert = tmp_path / "expert"
    out = bmil(capsys, "expert", "train", "Pendulum-v1", "--out", expert, "--timesteps", 300,
               "--set", "learning_starts=100")
    assert "[Pendulum-v1] best policy:" in out
    assert read_json(expert / "expert.json")["task"] == "Pendulum-v1" and (expert / "best_policy.pt").is_file()
    assert "Pendulum-v1:" in bmil(capsys, "expert", "eval", "Pendulum-v1", "--policy", expert, "--episodes", 1)

    # demonstrations: the base task's full observation, the view cut at load time
    pend = tmp_path / "pendulum.npz"
    bmil(capsys, "demos", "record", "Pendulum-v1", "--policy", expert, "--episodes", 2, "--deterministic", "--out", pend)
    info = json.loads(bmil(capsys, "demos", "info", "Pendulum-v1[0,1]", "--path", pend, "--json"))
    assert (info["task"], info["episodes"], info["obs_dim"], info["full_obs_dim"]) == ("Pendulum-v1[0,1]", 2, 2, 3)
    demos = tmp_path / "my_pendulum.npz"
    bmil(capsys, "demos", "record", BASE, "--policy", expert / "best_policy.pt", "--episodes", 8, "--deterministic",
         "--out", demos)
    info = json.loads(bmil(capsys, "demos", "info", TASK, "--path", demos, "--json"))
    assert (info["task"], info["episodes"], info["obs_dim"], info["full_obs_dim"]) == (TASK, 8, 2, 3)

    # a sweep: each run a `bmil train` subprocess that knows the task by its name alone
    runs = tmp_path / "runs"
    out = bmil(capsys, "sweep", "--algos", "bmil,gail", "--tasks", TASK, "--seeds", 0, "--timesteps", 1200,
               "--demos", demos, "--out", runs, "--workers", 1, "--set", "run.final_eval_episodes=2")
    assert "2 ran, 0 skipped, 0 failed" in out
    # folders name the task as it is, but for the ':' that Windows refuses in a path
    run = {a: runs / a / "my_pkg.envs_MyPendulum-v0[-theta_dot]" / "seed0" for a in ("bmil", "gail")}
    for algo, d in run.items():
        cfg = read_json(d / "config.json")["config"]
        assert (cfg["algo"], cfg["task"], cfg["demos_path"]) == (algo, TASK, str(demos))
        assert read_json(d / "summary.json")["task"] == TASK
        assert (d / "model.pt").is_file() and (d / "training.png").is_file()

        res = json.loads(bmil(capsys, "eval", d, "--episodes", 1, "--json"))
        assert (res["algo"], res["task"]) == (algo, TASK)

        probe = json.loads(bmil(capsys, "probe", d, "--episodes", 4, "--json"))
        assert (probe["task"], probe["hidden_sensors"], list(probe["r2_per_sensor"])) == (TASK, 1, ["theta_dot[0]"])
        assert probe["source"] == ("belief" if algo == "bmil" else "observation")
        assert read_json(d / "probe.json")["r2_overall"] == probe["r2_overall"]

    assert "report:" in bmil(capsys, "report", runs, "--out", tmp_path / "report")
    report = (tmp_path / "report" / "report.md").read_text()
    assert f"| {TASK} |" in report and "## Belief probes" in report
    assert re.search(r"\| bmil\b", report) and re.search(r"\| gail\b", report)
    assert (tmp_path / "report" / "learning_curves.png").is_file()

    # the Python route: a finished run as an SB3-style policy
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    from bmil import BMILPolicy
    from bmil.envs import make_env

    policy = BMILPolicy.load(run["bmil"])
    env = make_env(policy.task)
    obs, _ = env.reset(seed=0)
    state, episode_start = None, True
    for _ in range(3):
        action, state = policy.predict(obs, state, episode_start, deterministic=True)
        obs, *_ = env.step(action)
        episode_start = False
    assert action.shape == (1,) and obs.shape == (2,)
    mean, _ = evaluate_policy(policy, Monitor(make_env(policy.task)), n_eval_episodes=1)
    assert isinstance(mean, float)


def test_sweep_task_list_keeps_a_views_commas(tmp_path):
    from bmil.experiments.sweep import plan, split_names

    tasks = split_names("Pendulum-v1[0,1], InvertedPendulum-P")
    assert tasks == ["Pendulum-v1[0,1]", "InvertedPendulum-P"]
    specs = plan(split_names("bmil,gail"), tasks, [0], 100, tmp_path)
    assert [(s.algo, s.task) for s in specs] == [("bmil", "Pendulum-v1[0,1]"), ("gail", "Pendulum-v1[0,1]"),
                                                 ("bmil", "InvertedPendulum-P"), ("gail", "InvertedPendulum-P")]
    assert specs[0].out == str(tmp_path / "bmil" / "Pendulum-v1[0,1]" / "seed0")
