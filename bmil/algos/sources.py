"""Sequence sources of an iteration besides the agent: the expert's streams and the replay."""

from __future__ import annotations

import numpy as np

from bmil.algos.carry import BeliefCarry
from bmil.algos.normalizer import ObsNormalizer
from bmil.algos.streams import EpisodeReplay, EpisodeStreams, ObsStack, to_torch


class ExpertSource:
    """Streams replaying expert demonstrations from their start, c steps per iteration
    (Algorithm 1, line 12), with their belief carries and observation stack."""

    def __init__(self, cfg, demos: list, rng: np.random.Generator, normalizer: ObsNormalizer, model, device):
        r = cfg.rollout
        self.demos, self.norm, self.device, self.c = demos, normalizer, device, r.rollout_len
        self.obs_dim = demos[0][0].shape[1]
        self.streams = EpisodeStreams(r.num_expert_streams, rng, partition=r.expert_partition)
        self.carry = BeliefCarry.for_rollout(model.belief, r.num_expert_streams, r, device)
        self.disc_carry = BeliefCarry.for_rollout(model.disc_belief, r.num_expert_streams, r, device)
        size = model.cfg.obs_stack
        self.obs_stack = ObsStack(r.num_expert_streams, self.obs_dim, size) if size > 1 else None

    def next_batch(self) -> dict:
        """(c, 8, ...) tensors; the statistics see the expert observations before they are normalized."""
        raw = self.streams.next_batch(self.demos, self.c)
        self.norm.update(raw["obs"].reshape(-1, self.obs_dim))
        for k in ("obs", "next_obs", "prev_obs"):
            raw[k] = self.norm(raw[k])
        raw["obs_in"] = self.obs_stack.window(raw["obs"], raw["first"]) if self.obs_stack is not None else raw["obs"]
        ex = to_torch(raw, self.device)
        ex["prev_obs"] = ex["prev_obs"] * (1 - ex["first"][..., None])
        return ex

    def state_dict(self) -> dict:
        return {"streams": self.streams.state(),
                "obs_stack": None if self.obs_stack is None else self.obs_stack.past,
                "carry": self.carry.state_dict(), "disc_carry": self.disc_carry.state_dict()}

    def load_state_dict(self, s: dict) -> None:
        self.streams.load(s["streams"])
        if self.obs_stack is not None and s.get("obs_stack") is not None:
            self.obs_stack.past = s["obs_stack"]
        self.carry.load_state_dict(s["carry"])
        self.disc_carry.load_state_dict(s["disc_carry"])


class ReplaySource:
    """The most recent complete agent episodes (Algorithm 1, line 8), replayed whole by 32
    streams for the off-policy regularizer updates (lines 15-17)."""

    def __init__(self, cfg, rng: np.random.Generator, normalizer: ObsNormalizer, model, device, horizons: list[int]):
        r = cfg.rollout
        self.norm, self.device, self.c, self.horizons = normalizer, device, r.rollout_len, horizons
        self.min_episodes = r.replay_streams
        self.replay = EpisodeReplay(r.replay_episodes)
        self.streams = EpisodeStreams(r.replay_streams, rng)
        self.carry = BeliefCarry.for_rollout(model.belief, r.replay_streams, r, device)

    def ready(self) -> bool:
        return len(self.replay) >= self.min_episodes

    def add(self, obs, act) -> None:
        self.replay.add(obs, act)

    def __len__(self) -> int:
        return len(self.replay)

    @property
    def episodes(self):
        return self.replay.episodes

    def next_batch(self) -> dict:
        raw = self.streams.next_batch(self.replay.episodes, self.c, self.horizons)
        for n in self.horizons:
            w = raw[f"win{n}"]
            w["fwd_obs"] = self.norm(w["fwd_obs"]) * w["fwd_mask"][..., None]
            w["inv_obs"] = self.norm(w["inv_obs"]) * w["inv_mask"][..., None]
        raw["obs"] = self.norm(raw["obs"])
        return to_torch(raw, self.device)

    def state_dict(self) -> dict:
        return {"replay": self.replay.state(), "streams": self.streams.state(), "carry": self.carry.state_dict()}

    def load_state_dict(self, s: dict) -> None:
        self.replay.load(s["replay"])
        self.streams.load(s["streams"])
        self.carry.load_state_dict(s["carry"])
