"""Batches of agent environments: Gymnasium's SyncVectorEnv, or EnvPool's C++ pool (faster).

Both return the agent's (masked) observation and, for the environments that ended at this
step, the real final observation in ``info["final_obs"]``; the next observation is then
already the first one of the new episode.
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np

from bmil.envs.tasks import env_id, parse_task

# EnvPool tasks whose v5 dynamics and observations match Gymnasium's to rounding
# (tests/test_envs.py checks it); its Ant-v5 diverges within a few steps and its Humanoid-v5
# differs in contact forces, so those two stay on Gymnasium.
ENVPOOL_TASKS = ("Hopper", "HalfCheetah", "Walker2d", "InvertedDoublePendulum", "InvertedPendulum")
BACKENDS = ("gymnasium", "envpool")


def make_vector_env(task: str, num_envs: int, seed: int, backend: str = "gymnasium"):
    if backend == "gymnasium":
        from gymnasium.vector import AutoresetMode, SyncVectorEnv

        envs = SyncVectorEnv([lambda: gym.make(env_id(task)) for _ in range(num_envs)],
                             autoreset_mode=AutoresetMode.SAME_STEP)
        envs.bmil_seed = seed
        return envs
    if backend == "envpool":
        return EnvpoolVec(task, num_envs, seed)
    raise ValueError(f"unknown environment backend {backend!r}; known: {', '.join(BACKENDS)}")


class EnvpoolVec:
    """The subset of the SyncVectorEnv interface the trainer uses, on top of envpool."""

    def __init__(self, task: str, num_envs: int, seed: int, num_threads: int | None = None):
        try:
            import envpool
        except ImportError as e:
            raise ImportError("the envpool backend needs `pip install envpool` (the [fast] extra)") from e
        spec, view = parse_task(task)
        if spec.name not in ENVPOOL_TASKS:
            raise ValueError(f"the envpool backend is not available for {spec.name}: its EnvPool version does not "
                             f"match Gymnasium's {spec.env_id}; use rollout.env_backend=gymnasium "
                             f"(envpool works for {', '.join(ENVPOOL_TASKS)})")
        from bmil.envs import task_mask

        ref = gym.make(env_id(task))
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
