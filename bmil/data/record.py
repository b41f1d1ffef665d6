"""Roll any policy out on a task and record a seeded dataset of the full observation.

The policy follows Stable-Baselines3's ``predict(obs, state=None, episode_start=None,
deterministic=False) -> (actions, state)``: feed-forward SB3 policies ignore ``state`` and
``episode_start``, recurrent ones carry their state in it. A policy that acts on a view of a
task (a trained bmil agent on ``Hopper-P``) reads that view; the dataset stores the base
task's full observation, from which every view can be cut at load time.

Demonstrations hold the policy's sampled actions by default (``SAMPLED_ACTIONS``): with an
expert's mean action, the discriminator tells the agent's Gaussian samples from the expert's
steps by their noise alone (docs/results/fidelity.md, "What D reads").
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from bmil.data.dataset import FORMAT_VERSION, Demonstrations, validate
from bmil.envs import make_env, parse_task, task_mask
from bmil.utils.io import git_commit

SAMPLED_ACTIONS = True  # record the policy's sampled actions, not its mean action (see the module's text)


@dataclass
class LoadedPolicy:
    """A policy with SB3's ``predict``, the task whose observations it reads (a view, or the
    full observation), and what a dataset records about it (``expert_return``, ``expert_algo``,
    ``expert_sha256``, ``policy``: where it came from)."""

    policy: Any
    task: str
    metadata: dict = field(default_factory=dict)


def rollout_episodes(policy, task: str, episodes: int, seed: int, deterministic: bool = not SAMPLED_ACTIONS) -> dict:
    """Run ``episodes`` episodes of ``task`` side by side, episode i reset with seed + i. Sampled
    actions (``deterministic=False``) are seeded with ``seed`` too, so that a second rollout gives
    the same actions: SB3 policies sample from torch's global generator, forked here so that the
    caller's stream (an expert's training, a trainer's initialisation) is left as it was; a policy
    with its own noise generator and a ``seed(int)`` method to reseed it (``BMILPolicy``) is reseeded.

    One batched ``predict`` per step. A feed-forward policy (its ``predict`` returns no state)
    gets the rows of the running episodes only; a recurrent one gets every row at every step,
    so that its state keeps one row per episode (the actions of finished episodes are dropped).
    """
    if deterministic:
        return _rollout(policy, task, episodes, seed, deterministic)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        reseed = getattr(policy, "seed", None)
        if callable(reseed):
            reseed(seed)
        return _rollout(policy, task, episodes, seed, deterministic)


def _rollout(policy, task: str, episodes: int, seed: int, deterministic: bool) -> dict:
    envs = [make_env(task) for _ in range(episodes)]
    viewed = task_mask(task) is not None
    low, high = envs[0].action_space.low, envs[0].action_space.high
    first = [e.reset(seed=seed + i) for i, e in enumerate(envs)]
    obs = np.stack([o for o, _ in first])
    ep_obs = [[info["full_obs"] if viewed else o] for o, info in first]
    ep_act, ep_rew, ep_term, ep_trunc = ([[] for _ in envs] for _ in range(4))
    starts = np.ones(episodes, bool)
    state, recurrent = None, None
    active = list(range(episodes))
    while active:
        batch = active if recurrent is False else list(range(episodes))
        acts, state = policy.predict(obs[batch], state=state, episode_start=starts[batch],
                                     deterministic=deterministic)
        if recurrent is None:
            recurrent = state is not None
        row = {i: k for k, i in enumerate(batch)}
        starts[:] = False
        still = []
        for i in active:
            a = np.clip(acts[row[i]], low, high)  # what the environment applies (SB3 already clips)
            o, r, term, trunc, info = envs[i].step(a)
            obs[i] = o
            ep_obs[i].append(info["full_obs"] if viewed else o)
            ep_act[i].append(a)
            ep_rew[i].append(r)
            ep_term[i].append(term)
            ep_trunc[i].append(trunc)
            if not (term or trunc):
                still.append(i)
        active = still
    for e in envs:
        e.close()
    cat = lambda xs, dt: np.concatenate([np.asarray(x, dt) for x in xs])
    return dict(observations=cat(ep_obs, np.float32), actions=cat(ep_act, np.float32),
                rewards=cat(ep_rew, np.float32), terminations=cat(ep_term, bool), truncations=cat(ep_trunc, bool),
                episode_lengths=np.array([len(a) for a in ep_act], np.int64),
                episode_returns=np.array([float(np.sum(r)) for r in ep_rew]),
                episode_seeds=np.arange(seed, seed + episodes, dtype=np.int64))


def record(source: LoadedPolicy, episodes: int = 50, seed: int = 0,
           deterministic: bool = not SAMPLED_ACTIONS) -> Demonstrations:
    """Record ``episodes`` episodes of a policy, episode i reset with seed + i: its sampled
    actions (seeded, so a second recording is the same), or with ``deterministic`` its mean action.
    """
    spec, _ = parse_task(source.task)
    arrays = rollout_episodes(source.policy, source.task, episodes, seed, deterministic=deterministic)
    meta = {
        "task": spec.name, "env_id": spec.env_id, "format_version": FORMAT_VERSION, **source.metadata,
        "policy_task": source.task, "seed": seed, "episodes": episodes, "deterministic_policy": deterministic,
        "commit": git_commit(), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    d = Demonstrations(metadata=meta, **arrays)
    validate(d, "recorded data")
    return d
