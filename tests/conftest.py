import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    # Never touch the user's cache or Minari folder from tests.
    monkeypatch.setenv("BMIL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


# A tiny finished run of `bmil train` (InvertedPendulum-P, 20 updates, 3 final episodes from seed 123),
# trained once per session; tests that change a run work on a copy (copy_run).
TINY_TASK = "InvertedPendulum-P"
TINY_ARGS = ["--task", TINY_TASK, "--no-progress", "--eval-every", "0", "--eval-episodes", "2",
             "--set", "rollout.num_envs=4", "--set", "rollout.num_expert_streams=2", "--set", "rollout.replay_streams=2",
             "--set", "rollout.num_demos=5", "--set", "run.final_eval_episodes=3", "--set", "run.final_eval_seed=123",
             "--set", "run.log_every=1"]
TINY_STEPS = 400


@pytest.fixture(scope="session")
def finished_run(tmp_path_factory):
    from bmil.cli import main

    root = tmp_path_factory.mktemp("finished")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("BMIL_CACHE", str(root / "cache"))
        assert main(["train", *TINY_ARGS, "--timesteps", str(TINY_STEPS), "--out", str(root / "run")]) == 0
    return root / "run"


@pytest.fixture
def copy_run(finished_run, tmp_path):
    import shutil

    def copy(name="run"):
        return Path(shutil.copytree(finished_run, tmp_path / name, ignore=shutil.ignore_patterns(".lock")))

    return copy
