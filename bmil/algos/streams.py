"""Sequence sources: streams replaying whole expert or agent episodes, and the agent replay buffer."""

from __future__ import annotations

from collections import deque

import numpy as np
import torch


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

    def __init__(self, num_streams: int, rng: np.random.Generator, partition: bool = False):
        self.B = num_streams
        self.rng = rng
        self.partition = partition
        self.cur: list = [None] * num_streams
        self.pos = np.zeros(num_streams, np.int64)

    def _draw(self, source, i: int):
        n = len(source)
        if not self.partition:
            return source[int(self.rng.integers(n))]
        # stream i's own share source[i::B] (with fewer episodes than streams, episode i mod n)
        if n < self.B:
            return source[i % n]
        return source[i + self.B * int(self.rng.integers(len(range(i, n, self.B))))]

    def next_batch(self, source, c: int, horizons: list[int] = ()) -> dict:
        """The next c steps of every stream as (c, B, ...) arrays, with regularizer windows.

        Each piece of an episode a stream walks through is copied once, with P steps of context on
        either side (zeros outside the episode), into a slab; every array of the batch is then one
        gather from the stacked slabs. Same values as :func:`bmil.algos.losses.window_targets`."""
        segs = []  # (window offset t, stream i, episode, first step s0, steps m)
        for i in range(self.B):
            t = 0
            while t < c:
                if self.cur[i] is None or self.pos[i] >= len(self.cur[i][1]):
                    self.cur[i], self.pos[i] = self._draw(source, i), 0
                ep = self.cur[i]
                s0 = int(self.pos[i])
                m = min(c - t, len(ep[1]) - s0)
                segs.append((t, i, ep, s0, m))
                self.pos[i] += m
                t += m
        P = max([1, *horizons])
        L = c + 2 * P  # slab row q holds episode step s0 - P + q
        od, ad = segs[0][2][0].shape[1], segs[0][2][1].shape[1]
        O = np.zeros((len(segs), L, od), np.float32)
        A = np.zeros((len(segs), L, ad), np.float32)
        for j, (_, _, (obs, act), s0, _) in enumerate(segs):
            lo = max(s0 - P, 0)
            O[j, lo - s0 + P:min(s0 + c + P, len(obs)) - s0 + P] = obs[lo:s0 + c + P]  # o_0 .. o_T
            A[j, lo - s0 + P:min(s0 + c + P, len(act)) - s0 + P] = act[lo:s0 + c + P]  # a_0 .. a_{T-1}
        m = np.array([sg[4] for sg in segs])
        J = np.repeat(np.arange(len(segs)), m)  # one entry per (segment, step)
        U = np.arange(len(J)) - np.repeat(np.cumsum(m) - m, m)  # step within the segment
        tt = np.repeat([sg[0] for sg in segs], m) + U  # row and column in the batch
        ii = np.repeat([sg[1] for sg in segs], m)
        s = np.repeat([sg[3] for sg in segs], m) + U  # step within the episode
        T = np.repeat([len(sg[2][1]) for sg in segs], m)  # episode length
        q = P + U

        def put(x):
            y = np.zeros((c, self.B) + x.shape[1:], x.dtype)
            y[tt, ii] = x
            return y

        out = {"obs": put(O[J, q]), "act": put(A[J, q]), "prev_act": put(A[J, q - 1]), "next_obs": put(O[J, q + 1]),
               "prev_obs": put(O[J, q - 1]), "first": put((s == 0).astype(np.float32))}
        for n in horizons:
            k = np.arange(n)
            fwd_mask, inv_mask = s + n <= T, s - n >= 0
            out[f"win{n}"] = {
                "fut_acts": put(A[J[:, None], q[:, None] + k]),  # a_s .. a_{s+n-1}, zeros past the end
                "past_acts": put(A[J[:, None], q[:, None] - n + k]),  # a_{s-n} .. a_{s-1}, zeros before 0
                "fwd_obs": put(O[J, q + n] * fwd_mask[:, None]), "inv_obs": put(O[J, q - n] * inv_mask[:, None]),
                "fwd_mask": put(fwd_mask.astype(np.float32)), "inv_mask": put(inv_mask.astype(np.float32))}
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
        out, self.past = stack_obs(self.past, obs, first)
        return out

    def window(self, obs: np.ndarray, first: np.ndarray) -> np.ndarray:
        return np.stack([self.push(obs[t], first[t]) for t in range(len(obs))])


def stack_obs(past: np.ndarray, obs: np.ndarray, first: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """o_t on top of the previous observations (zeros before an episode's start): (input, new past)."""
    past = past.copy()
    past[first > 0.5] = 0.0
    out = np.concatenate([obs[:, None], past], 1)
    return out.reshape(len(obs), -1), out[:, :-1].copy()


def to_torch(batch: dict, device) -> dict:
    out = {}
    for k, v in batch.items():
        if isinstance(v, dict):
            out[k] = to_torch(v, device)
        else:
            out[k] = torch.as_tensor(v, device=device)
    return out
