"""Roll a shipped expert out on the full observation and write a seeded dataset."""

from __future__ import annotations

import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from bmil.data.dataset import FORMAT_VERSION, Demonstrations, demos_path, shipped_path, validate
from bmil.envs import parse_task
from bmil.utils.io import git_commit


def rollout_episodes(policy, env_id: str, episodes: int, seed: int, deterministic: bool = True):
    """Run `episodes` seeded episodes side by side (one batched forward pass per step)."""
    envs = [gym.make(env_id) for _ in range(episodes)]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    ep_obs = [[o] for o in obs]
    ep_act, ep_rew, ep_term, ep_trunc = ([[] for _ in envs] for _ in range(4))
    active = list(range(episodes))
    while active:
        acts, _ = policy.predict(obs[active], deterministic=deterministic)
        still = []
        for j, i in enumerate(active):
            o, r, term, trunc, _ = envs[i].step(acts[j])
            obs[i] = o
            ep_obs[i].append(o)
            ep_act[i].append(acts[j])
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


def record_demos(task: str, episodes: int = 50, seed: int = 0, out: str | Path | None = None,
                 ship: bool = False, stochastic: bool = False) -> Path:
    """Record ``episodes`` expert episodes, episode i reset with seed + i.

    By default the expert acts deterministically (its mean action). ``stochastic`` samples from
    the expert's policy instead (torch seeded with ``seed``), which gives demonstrations whose
    action sequences carry the expert's own noise.
    """
    import torch

    from bmil.experts.train import expert_fingerprint, load_expert

    spec, _ = parse_task(task)
    policy, info = load_expert(spec.name)
    t0 = time.time()
    torch.manual_seed(seed)
    arrays = rollout_episodes(policy, spec.env_id, episodes, seed, deterministic=not stochastic)
    meta = {
        "task": spec.name, "env_id": spec.env_id, "format_version": FORMAT_VERSION,
        "expert_return": info.get("return_mean"), "expert_algo": info.get("algo"),
        "expert_sha256": expert_fingerprint(spec.name),
        "seed": seed, "episodes": episodes, "deterministic_policy": not stochastic, "commit": git_commit(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    d = Demonstrations(metadata=meta, **arrays)
    validate(d, "recorded data")
    path = Path(out) if out is not None else (shipped_path(spec.name) if ship else demos_path(spec.name))
    d.save(path)
    kind = "stochastic" if stochastic else "deterministic"
    print(f"recorded {episodes} {kind} episodes of {spec.name} (return {d.episode_returns.mean():.1f} +- "
          f"{d.episode_returns.std():.1f}) in {time.time() - t0:.0f} s -> {path}")
    return path
