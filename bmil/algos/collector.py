"""The agent's side of an iteration: c steps in the vector environment (Algorithm 1, lines 3-8)."""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from bmil.algos.carry import BeliefCarry
from bmil.algos.normalizer import ObsNormalizer
from bmil.algos.policy import act
from bmil.algos.streams import EpisodeReplay, ObsStack
from bmil.nets.beliefs import tree_map
from bmil.nets.model import BMILModel


class AgentCollector:
    """Steps the agent in ``num_envs`` environments: acting, resets, episode bookkeeping, the
    replay's finished episodes, and the values GAE bootstraps from.

    It owns the agent streams' belief carries (the policy's and, for GAIL-RR, D's own), which the
    update unrolls with gradients over the stored windows."""

    def __init__(self, cfg, model: BMILModel, envs, normalizer: ObsNormalizer, replay: EpisodeReplay | None,
                 generator: torch.Generator, device):
        r = cfg.rollout
        self.cfg, self.model, self.envs, self.norm, self.replay = cfg, model, envs, normalizer, replay
        self.gen, self.device = generator, device
        self.B, self.c = r.num_envs, r.rollout_len
        self.obs_dim = envs.single_observation_space.shape[0]
        self.act_dim = envs.single_action_space.shape[0]
        self.act_low = envs.single_action_space.low
        self.act_high = envs.single_action_space.high
        self.stack = model.cfg.obs_stack
        self.carry = BeliefCarry.for_rollout(model.belief, self.B, r, device)
        self.disc_carry = BeliefCarry.for_rollout(model.disc_belief, self.B, r, device)  # GAIL-RR's own D
        self.steps = 0  # agent environment steps
        self.episodes_done = 0
        self.episode_returns: deque = deque(maxlen=100)
        # the paper's metric: each agent environment's latest finished episode return
        self.latest_returns = np.full(self.B, np.nan)

    # ---------------------------------------------------------------- environment state
    def reset(self, seed: int, update_stats: bool = True) -> None:
        obs, _ = self.envs.reset(seed=[seed + i for i in range(self.B)])
        self.obs = obs.astype(np.float32)
        if update_stats:
            self.norm.update(self.obs)
        self.prev_act = np.zeros((self.B, self.act_dim), np.float32)
        self.prev_obs = np.zeros_like(self.obs)
        self.first = np.ones(self.B, np.float32)
        self.ep_ret = np.zeros(self.B)
        self.ep_obs = [[o] for o in self.obs]
        self.ep_act = [[] for _ in range(self.B)]
        self.carry.reset()
        self.disc_carry.reset()
        self.live = self.carry.state  # the belief the next acting step starts from
        self.obs_stack = ObsStack(self.B, self.obs_dim, self.stack) if self.stack > 1 else None

    def _t(self, x) -> torch.Tensor:
        return torch.as_tensor(x, device=self.device)

    def paper_return(self) -> float:
        """The paper's reported metric: the mean over the agent environments of each one's latest
        finished training episode (stochastic policy, true reward); NaN before any has finished."""
        done = self.latest_returns[np.isfinite(self.latest_returns)]
        return float(done.mean()) if len(done) else float("nan")

    # ---------------------------------------------------------------- one rollout
    @torch.no_grad()
    def collect(self) -> dict:
        """The next c steps of every environment as (c, B, ...) arrays (observations normalized
        with the statistics of the step they were seen at)."""
        model, c, B = self.model, self.c, self.B
        keys = ("obs", "obs_in", "act", "act_model", "prev_act", "first", "next_obs", "prev_obs", "nonterminal")
        buf = {k: [] for k in keys}
        truncated_any = []
        h = self.live
        for t in range(c):
            on = self.norm(self.obs)
            on_in = self.obs_stack.push(on, self.first) if self.obs_stack is not None else on
            a, _, h = act(model, self._t(on), self._t(self.prev_act), h, self._t(self.first), self._t(on_in),
                          self.gen)
            a = a.cpu().numpy()
            executed = np.clip(a, self.act_low, self.act_high)
            seen = executed if model.cfg.clip_actions else a  # what belief, D and replay read
            nxt, rew, term, trunc, info = self.envs.step(executed)
            nxt = nxt.astype(np.float32)
            done = term | trunc
            real_next = nxt.copy()
            if done.any():
                for i in np.flatnonzero(done):
                    real_next[i] = info["final_obs"][i]
            buf["obs"].append(on)
            buf["obs_in"].append(on_in)
            buf["act"].append(a.astype(np.float32))  # for log pi: the raw sample
            buf["act_model"].append(seen.astype(np.float32))
            buf["prev_act"].append(self.prev_act.copy())
            buf["first"].append(self.first.copy())
            buf["next_obs"].append(real_next)
            buf["prev_obs"].append(self.prev_obs.copy())
            buf["nonterminal"].append((~done).astype(np.float32))
            truncated_any.append(trunc & ~term)
            self._bookkeep(rew, done, real_next, nxt, seen)
            self.prev_obs = self.obs
            self.obs = nxt
            self.prev_act = buf["act_model"][-1]
            self.first = done.astype(np.float32)
            self.norm.update(nxt)
        self.steps += c * B
        batch = {k: np.asarray(v, np.float32) for k, v in buf.items()}
        batch["last_v"], batch["trunc_boot"] = self._bootstrap(buf, h, np.asarray(truncated_any))
        self.live = h  # b_{c-1}: the next rollout starts by stepping from it
        return batch

    def _bookkeep(self, rew, done, real_next, nxt, seen) -> None:
        self.ep_ret += rew
        for i in range(self.B):
            self.ep_obs[i].append(real_next[i])
            self.ep_act[i].append(seen[i])
        for i in np.flatnonzero(done):
            self.episode_returns.append(float(self.ep_ret[i]))
            self.latest_returns[i] = self.ep_ret[i]
            self.episodes_done += 1
            if self.replay is not None:
                self.replay.add(np.stack(self.ep_obs[i]), np.stack(self.ep_act[i]))
            self.ep_ret[i] = 0.0
            self.ep_obs[i] = [nxt[i]]
            self.ep_act[i] = []

    def _bootstrap(self, buf, h, truncated) -> tuple[np.ndarray, np.ndarray]:
        """V(b_c, o_c) after the window, and V at the final observation of time-limit ends
        (when loss.bootstrap_truncation; zeros otherwise)."""
        model, c, B = self.model, self.c, self.B
        on = self._t(self.norm(self.obs))
        h_next = model.belief.step(on, self._t(self.prev_act), h, self._t(self.first))[0] if model.belief is not None else None
        on_in = on
        if self.obs_stack is not None:
            past = self.obs_stack.past * (1 - self.first)[:, None, None]
            on_in = self._t(np.concatenate([on.cpu().numpy()[:, None], past], 1).reshape(len(on), -1))
        last_v = model.critic(model.features(h_next, on_in, False)).squeeze(-1)
        boot = np.zeros((c, B), np.float32)
        if self.cfg.loss.bootstrap_truncation and truncated.any():
            # the belief after the final observation: one more step from b_t
            for t, i in zip(*np.nonzero(truncated)):
                fo = self._t(self.norm(buf["next_obs"][t][i][None]))
                fo_in = fo
                if self.stack > 1:  # the final observation on top of the stack that acted at t
                    prev = buf["obs_in"][t][i][None, : (self.stack - 1) * self.obs_dim]
                    fo_in = torch.cat([fo, self._t(prev)], -1)
                bf = None
                if model.belief is not None:
                    bt = self._belief_at(buf, t, i)
                    bf = model.belief.step(fo, self._t(buf["act_model"][t][i][None]), bt,
                                           torch.zeros(1, device=self.device))[0]
                boot[t, i] = float(model.critic(model.features(bf, fo_in, False)).squeeze())
        return last_v.cpu().numpy(), boot

    def _belief_at(self, buf, t, i):
        """The belief state of env i after step t (no grad), recomputed from the window start:
        only needed at the rare time-limit ends."""
        m = self.model
        h = tree_map(lambda s: s[i:i + 1], self.carry.state)
        for s in range(t + 1):
            _, h = m.belief.step(self._t(buf["obs"][s][i][None]), self._t(buf["prev_act"][s][i][None]), h,
                                 self._t(buf["first"][s][i][None]))
        return h

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {"steps": self.steps, "episodes_done": self.episodes_done,
                "episode_returns": list(self.episode_returns), "latest_returns": self.latest_returns.copy()}

    def load_state_dict(self, s: dict) -> None:
        self.steps, self.episodes_done = s["steps"], s["episodes_done"]
        self.episode_returns = deque(s["episode_returns"], maxlen=100)
        if s.get("latest_returns") is not None:
            self.latest_returns = np.asarray(s["latest_returns"], float).copy()

