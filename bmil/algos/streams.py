"""Sequence sources: streams replaying whole expert or agent episodes, and the agent replay buffer."""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from bmil.algos.losses import window_targets


class EpisodeReplay:
    """The most recent complete agent episodes (raw observations incl. the final one, actions)."""

    def __init__(self, capacity: int):
        self.episodes: deque = deque(maxlen=capacity)

    def add(self, obs: np.ndarray, act: np.ndarray) -> None:
        self.episodes.append((np.asarray(obs, np.float32), np.asarray(act, np.float32)))

    def __len__(self) -> int:
        return len(self.episodes)

    def state(self):
        return {"capacity": self.episodes.maxlen, "episodes": list(self.episodes)}

    def load(self, state) -> None:
        self.episodes = deque(state["episodes"], maxlen=state["capacity"])


class EpisodeStreams:
    """B streams, each walking through whole episodes from their start, c steps per call.

    A finished episode is replaced by one drawn at random from ``source`` (a sequence of
    (obs, act) pairs). The belief of each stream is carried across calls by the trainer.
    """

    def __init__(self, num_streams: int, rng: np.random.Generator):
        self.B = num_streams
        self.rng = rng
        self.cur: list = [None] * num_streams
        self.pos = np.zeros(num_streams, np.int64)

    def _draw(self, source):
        return source[int(self.rng.integers(len(source)))]

    def next_batch(self, source, c: int, horizons: list[int] = ()) -> dict:
        """The next c steps of every stream as (c, B, ...) arrays, with regularizer windows."""
        segs = []  # (window offset t, stream i, obs, act, steps)
        for i in range(self.B):
            t = 0
            while t < c:
                if self.cur[i] is None or self.pos[i] >= len(self.cur[i][1]):
                    self.cur[i], self.pos[i] = self._draw(source), 0
                obs, act = self.cur[i]
                s0 = int(self.pos[i])
                m = min(c - t, len(act) - s0)
                segs.append((t, i, obs, act, np.arange(s0, s0 + m)))
                self.pos[i] += m
                t += m
        od, ad = segs[0][2].shape[1], segs[0][3].shape[1]
        z = lambda *d: np.zeros((c, self.B) + d, np.float32)
        out = {"obs": z(od), "act": z(ad), "prev_act": z(ad), "next_obs": z(od), "prev_obs": z(od), "first": z()}
        wins = {n: None for n in horizons}
        for t, i, obs, act, steps in segs:
            sl = slice(t, t + len(steps))
            out["obs"][sl, i] = obs[steps]
            out["act"][sl, i] = act[steps]
            out["next_obs"][sl, i] = obs[steps + 1]
            later = steps > 0
            out["prev_act"][sl, i][later] = act[steps[later] - 1]
            out["prev_obs"][sl, i][later] = obs[steps[later] - 1]
            out["first"][sl, i] = ~later
            for n in horizons:
                w = window_targets(obs, act, steps, n)
                if wins[n] is None:
                    wins[n] = {k: np.zeros((c, self.B) + v.shape[1:], np.float32) for k, v in w.items()}
                for k, v in w.items():
                    wins[n][k][sl, i] = v
        for n in horizons:
            out[f"win{n}"] = wins[n]
        return out

    def state(self):
        return {"cur": self.cur, "pos": self.pos.copy()}

    def load(self, state) -> None:
        self.cur, self.pos = list(state["cur"]), np.asarray(state["pos"]).copy()


class ObsStack:
    """o_t with the (size - 1) previous observations of each stream, zeros before the episode start."""

    def __init__(self, num_streams: int, obs_dim: int, size: int):
        self.size = size
        self.past = np.zeros((num_streams, size - 1, obs_dim), np.float32)

    def push(self, obs: np.ndarray, first: np.ndarray) -> np.ndarray:
        self.past[first > 0.5] = 0.0
        out = np.concatenate([obs[:, None], self.past], 1)
        self.past = out[:, :-1].copy()
        return out.reshape(len(obs), -1)

    def window(self, obs: np.ndarray, first: np.ndarray) -> np.ndarray:
        return np.stack([self.push(obs[t], first[t]) for t in range(len(obs))])


def to_torch(batch: dict, device) -> dict:
    out = {}
    for k, v in batch.items():
        if isinstance(v, dict):
            out[k] = to_torch(v, device)
        else:
            out[k] = torch.as_tensor(v, device=device)
    return out
