"""Environments for any task name."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from bmil.envs.tasks import check_spaces, observation_blocks, parse_task, view_indices
from bmil.envs.wrappers import PartialObservation


def reward_terms(info: dict) -> dict[str, float]:
    """The scalar ``reward_*`` entries of a step's info: Gymnasium's MuJoCo tasks split each step's
    reward into them (``reward_forward``, ``reward_ctrl``, ``reward_survive``, ...), so a return can
    be read as what it paid for."""
    return {k: float(v) for k, v in info.items() if k.startswith("reward_") and np.ndim(v) == 0}


def make_env(task: str, **kwargs) -> gym.Env:
    """One environment of a task: ``gymnasium.make`` of its base task (``kwargs`` go there, e.g.
    ``render_mode``), with the task's view applied by :class:`PartialObservation`, which puts the
    full observation in ``info["full_obs"]``. A task without a view is the bare environment."""
    spec, view = parse_task(task)
    env = gym.make(spec.env_id, **kwargs)
    try:
        check_spaces(env, task)
        if view is None:
            return env
        # blocks and size of this very environment: kwargs may change them (Ant's use_contact_forces)
        try:
            blocks = observation_blocks(env)
        except ValueError:
            blocks = None
        return PartialObservation(env, indices=view_indices(view, blocks, env.observation_space.shape[0], task))
    except Exception:
        env.close()
        raise


def make_partial(base_id: str, view: str, **kwargs) -> gym.Env:
    """Entry point of the registered bmil/<Name>-<view>-v5 tasks."""
    return PartialObservation(gym.make(base_id, **kwargs), view=view)
