"""Batches of agent environments: Gymnasium's SyncVectorEnv, or EnvPool's C++ pool (faster).

Both return the agent's (masked) observation and, for the environments that ended at this
step, the real final observation in ``info["final_obs"]``; the next observation is then
already the first one of the new episode.
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from bmil.envs.make import make_env
from bmil.envs.tasks import ENVPOOL_TASKS, parse_task, task_mask

# "auto": EnvPool where the task's spec says its EnvPool version matches Gymnasium's (its Ant-v5
# diverges within a few steps, its Humanoid-v5 differs in contact forces) and envpool is installed.
BACKENDS = ("gymnasium", "envpool", "auto")


def make_vector_env(task: str, num_envs: int, seed: int, backend: str = "gymnasium"):
    """``num_envs`` environments of any task name; ``seed`` seeds the batch (see the trainer)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown environment backend {backend!r}; known: {', '.join(BACKENDS)}")
    spec, _ = parse_task(task)
    if backend == "auto":
        backend = "envpool" if spec.envpool and importlib.util.find_spec("envpool") is not None else "gymnasium"
    if backend == "envpool":
        return EnvpoolVec(task, num_envs, seed)
    envs = SyncVectorEnv([lambda: make_env(task) for _ in range(num_envs)], autoreset_mode=AutoresetMode.SAME_STEP)
    envs.bmil_seed = seed
    return envs


class EnvpoolVec:
    """The subset of the SyncVectorEnv interface the trainer uses, on top of envpool."""

    def __init__(self, task: str, num_envs: int, seed: int, num_threads: int | None = None):
        spec, _ = parse_task(task)
        if not spec.envpool:
            raise ValueError(f"the envpool backend is not available for {spec.name}: bmil uses EnvPool only where "
                             f"its version of the task matches Gymnasium's (tests/test_envs.py checks it): "
                             f"{', '.join(ENVPOOL_TASKS)} (with any view); use rollout.env_backend=gymnasium "
                             f"(or auto)")
        try:
            import envpool  # optional: the [fast] extra
        except ImportError as e:
            raise ImportError("the envpool backend needs `pip install envpool` (the [fast] extra)") from e
        ref = make_env(task)
        self.single_observation_space = ref.observation_space
        self.single_action_space = ref.action_space
        ref.close()
        self.mask = task_mask(task)
        self.num_envs = num_envs
        self.pool = envpool.make_gymnasium(spec.env_id, num_envs=num_envs, seed=seed,
                                           num_threads=num_threads or min(num_envs, os.cpu_count() or 1))

    def _view(self, obs):
        obs = np.asarray(obs, np.float32)
        return obs if self.mask is None else obs[:, self.mask]

    def reset(self, seed=None):
        # EnvPool seeds each environment from the seed given at construction
        obs, _ = self.pool.reset()
        return self._view(obs), {}

    def step(self, actions):
        obs, rew, term, trunc, _ = self.pool.step(np.asarray(actions, np.float64))
        obs = self._view(obs)
        done = np.asarray(term) | np.asarray(trunc)
        info = {}
        if done.any():
            ids = np.flatnonzero(done).astype(np.int32)
            info["final_obs"] = obs.copy()
            fresh, _ = self.pool.reset(ids)
            obs[ids] = self._view(fresh)
        return obs, np.asarray(rew, np.float64), np.asarray(term), np.asarray(trunc), info

    def close(self):
        self.pool.close()
