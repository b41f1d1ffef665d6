"""Seeded evaluation episodes of a policy: `bmil eval`, the trainer's evaluations, probes and videos."""

from __future__ import annotations

import numpy as np

from bmil.algos.policy import BMILPolicy
from bmil.envs import make_env, reward_terms


def run_episodes(policy: BMILPolicy, task: str, episodes: int, deterministic: bool, seed: int = 10_000,
                 record=None, max_steps: int | None = None, make_kwargs: dict | None = None) -> dict:
    """Run ``episodes`` episodes side by side, episode i reset with seed + i and the policy's
    action noise seeded with ``seed``; ``record(i, features, info, env)`` sees every step
    (``features``: what the policy read, b_t or the feed-forward input). ``actions_at_bound``: the
    share of action components at the action space's bound, where clipping put them; an expert
    whose actions never sit there lets a discriminator tell the two apart by it. ``reward_terms``:
    the mean over episodes of each episode's sum of every ``reward_*`` entry of the environment's
    info (Gymnasium's MuJoCo tasks: ``reward_forward``, ``reward_ctrl``, ``reward_survive``, ...),
    so a return can be read as what it paid for."""
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    envs = [make_env(task, **(make_kwargs or {})) for _ in range(episodes)]
    obs, infos = [], []
    for i, e in enumerate(envs):
        o, inf = e.reset(seed=seed + i)
        obs.append(o)
        infos.append(inf)
    obs = np.stack(obs).astype(np.float32)
    policy.seed(seed)
    state, start = policy.initial_state(episodes), np.ones(episodes, np.float32)
    rets, lens = np.zeros(episodes), np.zeros(episodes, np.int64)
    space = envs[0].action_space
    at_bound = 0  # action components the policy sent exactly to a bound (its noise clipped there)
    terms: dict[str, np.ndarray] = {}
    active = np.ones(episodes, bool)
    while active.any():
        acts, state, feats = policy.step(obs, state, start, deterministic)
        start = np.zeros(episodes, np.float32)
        for i in np.flatnonzero(active):
            if record is not None:
                record(i, feats[i], infos[i], envs[i])
            at_bound += int(np.count_nonzero((acts[i] <= space.low) | (acts[i] >= space.high)))
            o, r, term, trunc, infos[i] = envs[i].step(acts[i])
            for k, v in reward_terms(infos[i]).items():
                terms.setdefault(k, np.zeros(episodes))[i] += v
            obs[i] = o
            rets[i] += r
            lens[i] += 1
            if term or trunc or (max_steps is not None and lens[i] >= max_steps):
                active[i] = False
    for e in envs:
        e.close()
    return {"return_mean": float(rets.mean()), "return_std": float(rets.std()), "episodes": episodes,
            "length_mean": float(lens.mean()), "returns": rets.tolist(), "seed": seed,
            "deterministic": deterministic, "reward_terms": {k: float(v.mean()) for k, v in terms.items()},
            "actions_at_bound": at_bound / max(1, int(lens.sum()) * int(np.prod(space.shape)))}
