"""A wrapper that makes any Box-observation Gymnasium task partially observed."""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from bmil.envs.tasks import indices_for, observation_blocks, view_blocks


class PartialObservation(gym.ObservationWrapper):
    """Keep only some entries of a Box observation.

    Give either ``indices`` (positions in the flat observation) or ``blocks`` (names of
    the environment's observation blocks, see :func:`bmil.envs.tasks.observation_blocks`),
    or ``view`` ('P' or 'V'). The full observation goes to ``info["full_obs"]`` for
    diagnostics (probes, dataset recording); agents must not read it.
    """

    def __init__(
        self,
        env: gym.Env,
        indices: Sequence[int] | None = None,
        blocks: Sequence[str] | None = None,
        view: str | None = None,
    ):
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise TypeError(f"PartialObservation needs a flat Box observation, got {space}")
        given = sum(x is not None for x in (indices, blocks, view))
        if given != 1:
            raise ValueError("give exactly one of indices, blocks or view")
        if indices is None:
            named = observation_blocks(env)
            names = list(blocks) if blocks is not None else view_blocks(named, view)
            indices = indices_for(named, names)
            self.kept_blocks = names
        else:
            self.kept_blocks = None
        idx = np.asarray(indices, dtype=np.int64)
        n = space.shape[0]
        if idx.ndim != 1 or idx.size == 0 or idx.min() < 0 or idx.max() >= n or len(set(idx.tolist())) != idx.size:
            raise ValueError(f"indices must be distinct positions in [0, {n}), got {idx.tolist()}")
        self.indices = idx
        self.full_obs_dim = n
        self.observation_space = gym.spaces.Box(space.low[idx], space.high[idx], dtype=space.dtype)

    def observation(self, observation):
        return observation[self.indices]

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        info["full_obs"] = obs
        return self.observation(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["full_obs"] = obs
        return self.observation(obs), reward, terminated, truncated, info
