"""Environments for any task name."""

from __future__ import annotations

import gymnasium as gym

from bmil.envs.tasks import check_spaces, observation_blocks, parse_task, view_indices
from bmil.envs.wrappers import PartialObservation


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
