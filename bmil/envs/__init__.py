"""Tasks: ``bmil.envs.make_env("Hopper-P")``, ``make_env("Swimmer-v5[qpos]")``, or
``gymnasium.make("bmil/Hopper-P-v5")`` after ``import bmil``. See :mod:`bmil.envs.tasks`."""

from __future__ import annotations

import gymnasium as gym

from bmil.envs.make import make_env, make_partial, reward_terms
from bmil.envs.tasks import (ENVPOOL_TASKS, PAPER_TASKS, TASKS, VIEWS, ObservationInfo, TaskSpec, View, check_task,
                             env_id, observation_blocks, observation_info, parse_task, parse_view, run_folder,
                             task_mask)
from bmil.envs.vector import BACKENDS, make_vector_env
from bmil.envs.wrappers import PartialObservation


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


__all__ = ["BACKENDS", "ENVPOOL_TASKS", "PAPER_TASKS", "TASKS", "VIEWS", "ObservationInfo", "TaskSpec", "View",
           "PartialObservation", "check_task", "env_id", "make_env", "make_partial", "make_vector_env", "run_folder",
           "observation_blocks", "observation_info", "parse_task", "parse_view", "register_all", "reward_terms",
           "task_mask"]
