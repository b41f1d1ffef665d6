"""Partially observed MuJoCo tasks: ``gymnasium.make("bmil/Hopper-P-v5")`` after ``import bmil``."""

from __future__ import annotations

import gymnasium as gym

from bmil.envs.tasks import PAPER_TASKS, TASKS, VIEWS, TaskSpec, env_id, observation_blocks, parse_task
from bmil.envs.wrappers import PartialObservation


def make_partial(base_id: str, view: str, **kwargs) -> gym.Env:
    """Entry point of the registered bmil/<Name>-<view>-v5 tasks."""
    return PartialObservation(gym.make(base_id, **kwargs), view=view)


def make_env(task: str, **kwargs) -> gym.Env:
    """Make a task from its CLI name ('Hopper-P', 'Hopper-V' or 'Hopper' for the full observation)."""
    return gym.make(env_id(task), **kwargs)


def task_mask(task: str):
    """Indices of the full v5 observation kept by a task's view (None for the full task)."""
    spec, view = parse_task(task)
    if view is None:
        return None
    env = gym.make(spec.env_id)
    try:
        from bmil.envs.tasks import indices_for, view_blocks

        blocks = observation_blocks(env)
        return indices_for(blocks, view_blocks(blocks, view))
    finally:
        env.close()


def register_all() -> None:
    for name, spec in TASKS.items():
        for view in VIEWS:
            gid = f"bmil/{name}-{view}-v5"
            if gid in gym.registry:
                continue
            gym.register(
                id=gid,
                entry_point="bmil.envs:make_partial",
                kwargs={"base_id": spec.env_id, "view": view},
                max_episode_steps=None,  # the base task already has its TimeLimit
            )


__all__ = ["PAPER_TASKS", "TASKS", "VIEWS", "TaskSpec", "PartialObservation", "make_env", "make_partial",
           "parse_task", "env_id", "task_mask", "observation_blocks", "register_all"]
