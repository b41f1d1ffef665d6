"""A trained agent acting in batches of environments: evaluation, probes and videos share it."""

from __future__ import annotations

import numpy as np
import torch

from bmil.algos.streams import ObsStack
from bmil.envs import make_env


class PolicyRunner:
    """Runs a BMILModel step by step over B parallel episodes (belief, stack and normalisation)."""

    def __init__(self, model, obs_rms, obs_clip: float, num: int, act_dim: int, seed: int = 0,
                 act_low=None, act_high=None):
        self.model, self.rms, self.clip = model, obs_rms, obs_clip
        self.bounds = (act_low, act_high) if model.cfg.clip_actions and act_low is not None else None
        self.num, self.act_dim = num, act_dim
        self.gen = torch.Generator().manual_seed(seed)
        self.dev = next(model.parameters()).device
        self.h = torch.zeros(num, model.cfg.belief_dim, device=self.dev)
        self.prev = torch.zeros(num, act_dim, device=self.dev)
        self.first = torch.ones(num, device=self.dev)
        size = model.cfg.obs_stack
        self.stack = ObsStack(num, model.obs_dim, size) if size > 1 else None

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        return np.clip((obs - self.rms.mean) / np.sqrt(self.rms.var + 1e-8), -self.clip, self.clip).astype(np.float32)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool) -> tuple[np.ndarray, np.ndarray]:
        """Actions for a (num, obs_dim) batch, and the features the policy read (for probes)."""
        on_np = self.normalize(obs)
        on = torch.as_tensor(on_np, device=self.dev)
        m = self.model
        if m.belief is not None:
            self.h = m.belief.step(on, self.prev, self.h, self.first)
        on_in = (torch.as_tensor(self.stack.push(on_np, self.first.cpu().numpy()), device=self.dev)
                 if self.stack is not None else on)
        a = m.actor.sample(m.features(self.h, on_in, False), deterministic=deterministic, generator=self.gen)
        # the belief reads the previous action as in training (clipped to the action space by default)
        self.prev = a if self.bounds is None else torch.clamp(a, torch.as_tensor(self.bounds[0], device=self.dev),
                                                              torch.as_tensor(self.bounds[1], device=self.dev))
        self.first = torch.zeros(self.num, device=self.dev)
        probe_in = self.h if m.belief is not None else on_in
        return a.cpu().numpy(), probe_in.cpu().numpy().copy()


def run_episodes(model, env_name: str, obs_rms, obs_clip: float, episodes: int, deterministic: bool,
                 seed: int = 10_000, record=None, max_steps: int | None = None, make_kwargs: dict | None = None) -> dict:
    """Run `episodes` seeded episodes side by side; ``record(i, features, info, env)`` sees every step."""
    envs = [make_env(env_name, **(make_kwargs or {})) for _ in range(episodes)]  # env_name: any task name
    obs, infos = [], []
    for i, e in enumerate(envs):
        o, inf = e.reset(seed=seed + i)
        obs.append(o)
        infos.append(inf)
    obs = np.stack(obs).astype(np.float32)
    low, high = envs[0].action_space.low, envs[0].action_space.high
    runner = PolicyRunner(model, obs_rms, obs_clip, episodes, envs[0].action_space.shape[0], seed,
                          act_low=low, act_high=high)
    rets, lens = np.zeros(episodes), np.zeros(episodes, np.int64)
    active = np.ones(episodes, bool)
    while active.any():
        acts, feats = runner.act(obs, deterministic)
        for i in np.flatnonzero(active):
            if record is not None:
                record(i, feats[i], infos[i], envs[i])
            o, r, term, trunc, infos[i] = envs[i].step(np.clip(acts[i], low, high))
            obs[i] = o
            rets[i] += r
            lens[i] += 1
            if term or trunc or (max_steps is not None and lens[i] >= max_steps):
                active[i] = False
    for e in envs:
        e.close()
    return {"return_mean": float(rets.mean()), "return_std": float(rets.std()), "episodes": episodes,
            "length_mean": float(lens.mean()), "returns": rets.tolist()}
