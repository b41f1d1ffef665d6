"""The belief state carried across updates, with the stored windows of truncated BPTT."""

from __future__ import annotations

from collections import deque

import torch

from bmil.nets.beliefs import cat_states, detach_state, slice_state, state_rows, state_to


class BeliefCarry:
    """The belief state of B streams, and the inputs of the windows since the last cut.

    Each unroll re-runs the belief with the current weights over the stored windows, from the
    detached state at the start of the oldest one: backpropagation through time is truncated
    there. ``cut()`` starts a new history (rollout.tbptt="sawtooth"); the deque's length bounds
    it (rollout.tbptt="sliding" keeps the last K windows)."""

    def __init__(self, belief, B: int, K: int, device=None):
        self.belief, self.B, self.device = belief, B, device
        self.state = belief.initial_state(B, device) if belief is not None else None
        self.hist: deque = deque(maxlen=K)

    def reset(self) -> None:
        """All streams start new episodes (e.g. after the environments restart)."""
        if self.belief is not None:
            self.state = self.belief.initial_state(self.B, self.device)
        self.hist.clear()

    def cut(self) -> None:
        """Detach here: the next unroll starts from the current (already detached) state."""
        self.hist.clear()

    def unroll(self, obs, prev_act, first):
        return BeliefCarry.unroll_many([self], [obs], [prev_act], [first])

    @staticmethod
    def stage_many(carries, obs, prev_act, first):
        """Store this window in each carry's history and return the belief's unroll inputs over the
        stored windows, the groups side by side: (obs, prev_act, state0, first), or None when the
        histories differ in length (after a resume), which :meth:`unroll_many` handles group by group."""
        for c, o, a, f in zip(carries, obs, prev_act, first):
            c.hist.append((c.state, o, a, f))
        k = len(carries[0].hist)
        if any(len(c.hist) != k for c in carries):
            return None

        def cat(field):  # (k * T, sum B, ...): the stored windows in time order, the groups side by side
            return torch.cat([torch.cat([c.hist[j][field] for c in carries], 1) for j in range(k)])

        return cat(1), cat(2), cat_states([c.hist[0][0] for c in carries]), cat(3)

    @staticmethod
    def finish_many(carries, s_end) -> None:
        """Each group's state after the unroll, detached: where the next window starts."""
        i = 0
        for c in carries:
            n = state_rows(c.state)
            c.state = detach_state(slice_state(s_end, i, i + n))
            i += n

    @staticmethod
    def unroll_many(carries, obs, prev_act, first):
        """Unroll several groups of streams of one belief module as one batch, the groups
        concatenated along the stream axis: rows are independent, so this is the same function
        as one unroll per group, with fewer and larger calls. Returns the beliefs (T, sum B, H)."""
        T = obs[0].shape[0]
        staged = BeliefCarry.stage_many(carries, obs, prev_act, first)
        if staged is None:  # histories of unequal length: one group at a time
            out = []
            for c in carries:
                _, o, a, f = c.hist.pop()  # appended again by the one-group call
                out.append(BeliefCarry.unroll_many([c], [o], [a], [f]))
            return torch.cat(out, 1)
        o, a, s0, f = staged
        b, s_end = carries[0].belief.unroll(o, a, s0, f)
        BeliefCarry.finish_many(carries, s_end)
        return b[-T:]

    def state_dict(self) -> dict:
        return {"state": self.state, "hist": list(self.hist), "K": self.hist.maxlen}

    def load_state_dict(self, s: dict) -> None:
        dev = self.device
        self.state = state_to(s["state"] if "state" in s else s["h"], dev)  # "h": files from before the protocol
        self.hist = deque([(state_to(e[0], dev), *(x.to(dev) for x in e[1:])) for e in s["hist"]], maxlen=s["K"])
