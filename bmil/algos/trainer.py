"""One trainer for BMIL and its variants: A2C with GAE on a GAIL reward, a belief module
trained by the imitation loss and regularized by multi-step predictions (Algorithm 1).

Each iteration:
  1. roll the agent out for c steps in 24 environments (lines 3-8);
  2. take the next c steps of 8 streams replaying expert demonstrations (line 12);
  3. reward r = -log(1 - D + eps) from the discriminator before its update (line 6);
  4. update D on detached beliefs (line 13);
  5. one step of the model optimizer on A2C (line 10) + L^IM (line 14) + the 1-step
     regularizers on the on-policy and expert streams;
  6. an off-policy step of the regularizers (1- and k-step) on 32 replay streams (line 15-17).
Backpropagation through time is truncated at the update: the GRU is re-run with gradients
over the stored inputs of the last ``tbptt_updates`` windows from a detached start state.
"""

from __future__ import annotations

import csv
import math
import pickle
import random
import signal
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.running_mean_std import RunningMeanStd

import bmil  # noqa: F401  (registers the tasks)
from bmil.algos import losses as L
from bmil.algos.config import TrainConfig, migrate, paper_timesteps
from bmil.algos.streams import EpisodeReplay, EpisodeStreams, ObsStack, to_torch
from bmil.data import load_demos
from bmil.envs import parse_task
from bmil.envs.vector import make_vector_env
from bmil.nets.model import BMILModel
from bmil.utils.io import atomic_write, git_commit, write_json

CKPT = "checkpoint.pt"


class NonFiniteError(RuntimeError):
    pass


class BeliefCarry:
    """The belief state of B streams, with the stored inputs of the last K windows (TBPTT)."""

    def __init__(self, B: int, H: int, K: int, device=None):
        self.h = torch.zeros(B, H, device=device)
        self.hist: deque = deque(maxlen=K)

    def unroll(self, belief, obs, prev_act, first):
        return BeliefCarry.unroll_many(belief, [self], [obs], [prev_act], [first])

    @staticmethod
    def unroll_many(belief, carries, obs, prev_act, first):
        """Unroll several groups of streams as one batch, the groups concatenated along the stream
        axis: rows of a GRU are independent, so this is the same function as one unroll per group,
        with fewer and larger calls. Returns the beliefs (T, sum of B, H)."""
        for c, o, a, f in zip(carries, obs, prev_act, first):
            c.hist.append((c.h, o, a, f))
        k, T = len(carries[0].hist), obs[0].shape[0]
        if any(len(c.hist) != k for c in carries):  # histories of unequal length (after a resume): one by one
            out = []
            for c in carries:
                _, o, a, f = c.hist.pop()  # appended again by the one-group call
                out.append(BeliefCarry.unroll_many(belief, [c], [o], [a], [f]))
            return torch.cat(out, 1)

        def cat(field):  # (k * T, sum B, ...): the stored windows in time order, the groups side by side
            return torch.cat([torch.cat([c.hist[j][field] for c in carries], 1) for j in range(k)])

        h0 = torch.cat([c.hist[0][0] for c in carries])
        b = belief.unroll(cat(1), cat(2), h0, cat(3))[-T:]
        i = 0
        for c in carries:
            c.h = b[-1, i:i + c.h.shape[0]].detach()
            i += c.h.shape[0]
        return b

    def cut(self) -> None:
        """Detach here: the next unroll starts from the current (already detached) state."""
        self.hist.clear()

    def state(self):
        return {"h": self.h, "hist": list(self.hist), "K": self.hist.maxlen}

    def load(self, s):
        dev = self.h.device
        self.h = s["h"].to(dev)
        self.hist = deque([tuple(x.to(dev) for x in entry) for entry in s["hist"]], maxlen=s["K"])


class Trainer:
    def __init__(self, cfg: TrainConfig, out: str | Path):
        self.cfg = cfg
        self.out = Path(out)
        self.commit = git_commit()  # the code that runs: taken now, not when the run ends
        r, m = cfg.rollout, cfg.model
        if cfg.run.threads:
            torch.set_num_threads(cfg.run.threads)
        self.device = torch.device(cfg.run.device)
        spec, view = parse_task(cfg.task)
        self.env_id = cfg.task  # evaluation makes it with bmil.envs.make_env (any task name)
        # seeding: python, numpy, torch and each environment
        random.seed(cfg.seed)
        np.random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.envs = make_vector_env(cfg.task, r.num_envs, cfg.seed * 1000, r.env_backend)
        self.obs_dim = self.envs.single_observation_space.shape[0]
        self.act_dim = self.envs.single_action_space.shape[0]
        self.act_low = self.envs.single_action_space.low
        self.act_high = self.envs.single_action_space.high
        # demonstrations, cut to the agent's view
        demos = load_demos(cfg.task, path=cfg.demos_path)
        if len(demos.episode_lengths) < r.num_demos:
            raise ValueError(f"{cfg.task}: {r.num_demos} demonstrations asked for, the dataset holds {demos.num_episodes}")
        eps = demos.view(cfg.task, n=r.num_demos) if view is not None else demos.episodes(n=r.num_demos)
        self.demos = [(e["obs"].astype(np.float32), e["actions"].astype(np.float32)) for e in eps]
        self.expert_return = float(np.mean([e["return"] for e in eps]))
        if self.demos[0][0].shape[1] != self.obs_dim:
            raise ValueError(f"demonstrations have observations of size {self.demos[0][0].shape[1]} "
                             f"but task {cfg.task} observes {self.obs_dim}")
        self.stack = m.obs_stack
        self.model = BMILModel(m, self.obs_dim, self.act_dim,
                               stack_dim=self.obs_dim * self.stack if self.stack > 1 else None).to(self.device)
        self.expert_obs_stack = ObsStack(r.num_expert_streams, self.obs_dim, self.stack) if self.stack > 1 else None
        self.model_params = self.model.model_parameters()
        self.disc_params = self.model.disc_parameters()
        # foreach: the same update as the per-tensor loop, in a few C++ calls instead of ~5 per tensor
        self.model_opt = torch.optim.RMSprop(self.model_params, lr=cfg.optim.lr, alpha=cfg.optim.alpha,
                                             eps=cfg.optim.eps, foreach=True)
        self.disc_opt = torch.optim.RMSprop(self.model.disc_parameters(), lr=cfg.optim.disc_lr, alpha=cfg.optim.alpha,
                                            eps=cfg.optim.eps, foreach=True)
        self.obs_rms = RunningMeanStd(shape=(self.obs_dim,))
        self.horizons = m.horizons() if self.model.reg is not None else []
        H = m.belief_dim
        self.agent_carry = BeliefCarry(r.num_envs, H, r.tbptt_updates, self.device)
        self.expert_carry = BeliefCarry(r.num_expert_streams, H, r.tbptt_updates, self.device)
        self.replay_carry = BeliefCarry(r.replay_streams, H, r.tbptt_updates, self.device)
        self.disc_carry = BeliefCarry(r.num_envs, H, r.tbptt_updates, self.device)  # GAIL-RR's own recurrent D
        self.disc_expert_carry = BeliefCarry(r.num_expert_streams, H, r.tbptt_updates, self.device)
        self.carries = (self.agent_carry, self.expert_carry, self.replay_carry, self.disc_carry, self.disc_expert_carry)
        if cfg.loss.grad_clip == "joint" and cfg.loss.imitation_disc == "post_update":
            raise ValueError("loss.grad_clip=joint clips D together with the model, so both step together: "
                             "it needs loss.imitation_disc=pre_update")
        if r.tbptt not in ("sawtooth", "sliding"):
            raise ValueError(f"rollout.tbptt must be 'sawtooth' or 'sliding', got {r.tbptt!r}")
        self.expert_streams = EpisodeStreams(r.num_expert_streams, self.rng, partition=r.expert_partition)
        self.replay_streams = EpisodeStreams(r.replay_streams, self.rng)
        self.use_replay = self.model.reg is not None and r.replay_episodes > 0
        self.replay = EpisodeReplay(r.replay_episodes)
        self.bc = cfg.loss.objective == "bc"
        if cfg.loss.objective not in ("gail", "bc"):
            raise ValueError(f"loss.objective must be 'gail' or 'bc', got {cfg.loss.objective!r}")
        self.bc_samples = 0
        self.steps_per_update = (r.num_expert_streams if self.bc else r.num_envs) * r.rollout_len
        self.total_updates = max(1, math.ceil(cfg.run.timesteps / self.steps_per_update))
        self.update = 0
        self.agent_steps = 0
        self.episode_returns: deque = deque(maxlen=100)
        # the paper's metric: each agent environment's latest finished episode return
        self.latest_returns = np.full(r.num_envs, np.nan)
        self.episodes_done = 0
        self.last_eval = None
        self.evals: list = []
        self.elapsed = 0.0
        self._reset_envs(seed=cfg.seed * 1000)

    # ------------------------------------------------------------ environment state
    def _reset_envs(self, seed: int, update_rms: bool = True) -> None:
        n = self.cfg.rollout.num_envs
        obs, _ = self.envs.reset(seed=[seed + i for i in range(n)])
        self.obs = obs.astype(np.float32)
        if update_rms:
            self.obs_rms.update(self.obs)
        self.prev_act = np.zeros((n, self.act_dim), np.float32)
        self.prev_obs = np.zeros_like(self.obs)
        self.first = np.ones(n, np.float32)
        self.ep_ret = np.zeros(n)
        self.ep_obs = [[o] for o in self.obs]
        self.ep_act = [[] for _ in range(n)]
        self.agent_carry.h = torch.zeros_like(self.agent_carry.h)
        self.agent_carry.hist.clear()
        self.disc_carry.h = torch.zeros_like(self.disc_carry.h)
        self.disc_carry.hist.clear()
        self.h_live = torch.zeros_like(self.agent_carry.h)
        self.agent_obs_stack = ObsStack(n, self.obs_dim, self.stack) if self.stack > 1 else None

    def _t(self, x) -> torch.Tensor:
        return torch.as_tensor(x, device=self.device)

    def norm(self, x: np.ndarray) -> np.ndarray:
        c = self.cfg.rollout.obs_clip
        return np.clip((x - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + 1e-8), -c, c).astype(np.float32)

    # ------------------------------------------------------------ one iteration
    @torch.no_grad()
    def _rollout(self) -> dict:
        r, model = self.cfg.rollout, self.model
        c, B = r.rollout_len, r.num_envs
        keys = ("obs", "obs_in", "act", "act_model", "prev_act", "first", "next_obs", "prev_obs", "nonterminal")
        buf = {k: [] for k in keys}
        truncated_any = []
        h = self.h_live
        for t in range(c):
            on = self.norm(self.obs)
            on_t = self._t(on)
            first_t = self._t(self.first)
            if model.belief is not None:
                h = model.belief.step(on_t, self._t(self.prev_act), h, first_t)
            on_in = self.agent_obs_stack.push(on, self.first) if self.agent_obs_stack is not None else on
            feats = model.features(h, self._t(on_in), False)
            act = model.actor.sample(feats, generator=self.gen).cpu().numpy()
            executed = np.clip(act, self.act_low, self.act_high)
            seen = executed if model.cfg.clip_actions else act  # what belief, D and replay read
            nxt, rew, term, trunc, info = self.envs.step(executed)
            nxt = nxt.astype(np.float32)
            done = term | trunc
            real_next = nxt.copy()
            if done.any():
                for i in np.flatnonzero(done):
                    real_next[i] = info["final_obs"][i]
            buf["obs"].append(on)
            buf["obs_in"].append(on_in)
            buf["act"].append(act.astype(np.float32))  # for log pi: the raw sample
            buf["act_model"].append(seen.astype(np.float32))
            buf["prev_act"].append(self.prev_act.copy())
            buf["first"].append(self.first.copy())
            buf["next_obs"].append(real_next)
            buf["prev_obs"].append(self.prev_obs.copy())
            buf["nonterminal"].append((~done).astype(np.float32))
            truncated_any.append(trunc & ~term)
            self.ep_ret += rew
            for i in range(B):
                self.ep_obs[i].append(real_next[i])
                self.ep_act[i].append(seen[i])
            if done.any():
                for i in np.flatnonzero(done):
                    self.episode_returns.append(float(self.ep_ret[i]))
                    self.latest_returns[i] = self.ep_ret[i]
                    self.episodes_done += 1
                    if self.use_replay:
                        self.replay.add(np.stack(self.ep_obs[i]), np.stack(self.ep_act[i]))
                    self.ep_ret[i] = 0.0
                    self.ep_obs[i] = [nxt[i]]
                    self.ep_act[i] = []
            self.prev_obs = self.obs
            self.obs = nxt
            self.prev_act = buf["act_model"][-1]
            self.first = done.astype(np.float32)
            self.obs_rms.update(nxt)
        self.agent_steps += c * B
        # bootstrap values: V(b_c, o_c), and V at the final observation of time-limit ends
        on = self._t(self.norm(self.obs))
        if model.belief is not None:
            h_next = model.belief.step(on, self._t(self.prev_act), h, self._t(self.first))
        else:
            h_next = h
        self.h_live = h  # b_{c-1}: the next rollout starts by stepping from it
        on_in = on
        if self.agent_obs_stack is not None:
            past = self.agent_obs_stack.past * (1 - self.first)[:, None, None]
            on_in = self._t(np.concatenate([on.cpu().numpy()[:, None], past], 1).reshape(len(on), -1))
        last_v = model.critic(model.features(h_next, on_in, False)).squeeze(-1)
        boot = np.zeros((c, B), np.float32)
        if self.cfg.loss.bootstrap_truncation:
            tr = np.asarray(truncated_any)
            if tr.any():
                # the belief after the final observation: one more step from b_t
                for t, i in zip(*np.nonzero(tr)):
                    fo = self._t(self.norm(buf["next_obs"][t][i][None]))
                    fo_in = fo
                    if self.stack > 1:  # the final observation on top of the stack that acted at t
                        prev = buf["obs_in"][t][i][None, : (self.stack - 1) * self.obs_dim]
                        fo_in = torch.cat([fo, self._t(prev)], -1)
                    if model.belief is not None:
                        bt = self._belief_at(buf, t, i)
                        bf = model.belief.step(fo, self._t(buf["act_model"][t][i][None]), bt, torch.zeros(1, device=self.device))
                    else:
                        bf = torch.zeros(1, 0, device=self.device)
                    boot[t, i] = float(model.critic(model.features(bf, fo_in, False)).squeeze())
        batch = {k: np.asarray(v, np.float32) for k, v in buf.items()}
        batch["trunc_boot"] = boot
        batch["last_v"] = last_v.cpu().numpy()
        return batch

    def _belief_at(self, buf, t, i):
        """Recompute b_t of env i (no grad) from the window start: only needed at rare time-limit ends."""
        m = self.model
        h = self.agent_carry.h[i:i + 1]
        for s in range(t + 1):
            h = m.belief.step(self._t(buf["obs"][s][i][None]), self._t(buf["prev_act"][s][i][None]), h,
                              self._t(buf["first"][s][i][None]))
        return h

    def _onestep_windows(self, b: dict) -> dict:
        """Horizon-1 regularizer inputs for a (c, B) batch of stream steps, flattened."""
        f = lambda x: x.reshape(-1, *x.shape[2:])
        first = f(b["first"])
        w = {"fut_acts": f(b["act"])[:, None], "past_acts": f(b["prev_act"])[:, None],
             "fwd_obs": f(b["next_obs"]), "inv_obs": f(b["prev_obs"]),
             "fwd_mask": torch.ones(first.shape[0], dtype=torch.bool, device=self.device),
             "inv_mask": first < 0.5}
        if self.cfg.loss.inverse_first == "first_obs":
            # at an episode start the inverse term predicts o_0 from (b_0, enc(a_{-1} = 0))
            start = (first > 0.5)[:, None]
            w["inv_obs"] = torch.where(start, f(b["obs"]), w["inv_obs"])
            w["past_acts"] = w["past_acts"] * (~start)[:, None]
            w["inv_mask"] = torch.ones_like(w["inv_mask"])
        return w

    def _reg_target(self):
        if self.cfg.model.reg_space == "encoding":
            enc = self.model.belief.obs_enc
            return lambda o: enc(o).detach()
        return lambda o: o

    def _normed(self, b: dict, keys=("obs", "next_obs", "prev_obs")) -> dict:
        for k in keys:
            if k in b:
                b[k] = self.norm(b[k])
        return b

    def _progress(self) -> int:
        return self.bc_samples if self.bc else self.agent_steps

    def _expert_batch(self) -> dict:
        c = self.cfg.rollout.rollout_len
        ex_raw = self.expert_streams.next_batch(self.demos, c)
        self.obs_rms.update(ex_raw["obs"].reshape(-1, self.obs_dim))
        ex_raw = self._normed(ex_raw)
        if self.expert_obs_stack is not None:
            ex_raw["obs_in"] = self.expert_obs_stack.window(ex_raw["obs"], ex_raw["first"])
        else:
            ex_raw["obs_in"] = ex_raw["obs"]
        ex = to_torch(ex_raw, self.device)
        ex["prev_obs"] = ex["prev_obs"] * (1 - ex["first"][..., None])
        return ex

    def _bc_iteration(self) -> dict:
        """Behavioural cloning: maximise log pi(a_E | b_E, o_E) on the expert streams."""
        model = self.model
        ex = self._expert_batch()
        if model.belief is not None:
            b = self.expert_carry.unroll(model.belief, ex["obs"], ex["prev_act"], ex["first"])
        else:
            b = torch.zeros(*ex["obs"].shape[:2], 0, device=self.device)
        loss = -model.actor.log_prob(model.features(b, ex["obs_in"], False), ex["act"]).mean()
        self._check_finite(loss, {"bc_loss": loss.item()})
        self.model_opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = float(torch.nn.utils.clip_grad_norm_(self.model_params, self.cfg.loss.max_grad_norm, foreach=True))
        self.model_opt.step()
        self.bc_samples += ex["obs"].shape[0] * ex["obs"].shape[1]
        return {"bc_loss": loss.item(), "grad_norm": gn, "disc_acc_agent": float("nan"), "disc_acc_expert": float("nan")}

    def _iteration(self) -> dict:
        r = self.cfg.rollout
        if r.tbptt == "sawtooth" and self.update % r.tbptt_updates == 0:
            for carry in self.carries:
                carry.cut()
        if self.bc:
            return self._bc_iteration()
        cfg, model, lc = self.cfg, self.model, self.cfg.loss
        r = cfg.rollout
        c = r.rollout_len
        agnostic = lc.belief_training == "agnostic"
        roll = self._rollout()
        # raw next/prev obs are normalized with the current statistics for the regularizers
        roll["next_obs"] = self.norm(roll["next_obs"])
        roll["prev_obs"] = self.norm(roll["prev_obs"]) * (1 - roll["first"][..., None])
        ag = to_torch(roll, self.device)
        ex = self._expert_batch()

        # Agent (first B columns) and expert streams go through every network as one batch; the
        # losses take their own parts, so this is the same computation with half the calls.
        B = r.num_envs
        both = {k: torch.cat([ag[k], ex[k]], 1) for k in ("obs_in", "prev_act", "first")}
        both["act"] = torch.cat([ag["act_model"], ex["act"]], 1)  # the networks read executed actions
        seqs = [[ag[k], ex[k]] for k in ("obs", "prev_act", "first")]
        # beliefs with gradient over the window
        if model.belief is not None:
            b = BeliefCarry.unroll_many(model.belief, [self.agent_carry, self.expert_carry], *seqs)
        else:
            b = torch.zeros(c, B + r.num_expert_streams, 0, device=self.device)
        db = None
        if model.disc_belief is not None:
            db = BeliefCarry.unroll_many(model.disc_belief, [self.disc_carry, self.disc_expert_carry], *seqs)
        b_ag = b[:, :B]

        # ---- discriminator: reward before its update, then one update on detached beliefs
        logit = model.disc(model.disc_features(b, db, both["obs_in"], detach_belief=True), both["act"])
        logit_ag, logit_ex = logit[:, :B], logit[:, B:]
        with torch.no_grad():
            reward = L.gail_reward(logit_ag, lc.reward_eps)
        lab_ag = L.soft_labels(logit_ag.numel(), *lc.agent_label, generator=self.gen).to(self.device).view_as(logit_ag)
        lab_ex = L.soft_labels(logit_ex.numel(), *lc.expert_label, generator=self.gen).to(self.device).view_as(logit_ex)
        d_bce = L.disc_bce(logit_ag, logit_ex, lab_ag, lab_ex)
        acc_ag, acc_ex = L.disc_accuracy(logit_ag.detach(), logit_ex.detach())
        self.disc_opt.zero_grad(set_to_none=True)
        (lc.disc_coef * d_bce).backward()
        if lc.imitation_disc == "post_update":  # D steps before L^IM reads it (unclipped)
            self.disc_opt.step()

        # ---- A2C on the belief (task-aware: gradients reach the belief)
        feats = model.features(b_ag, ag["obs_in"], detach_belief=agnostic)
        values = model.critic(feats).squeeze(-1)
        logp = model.actor.log_prob(feats, ag["act"])
        rew = reward + lc.gamma * ag["trunc_boot"]
        adv, ret = L.gae(rew, values.detach(), ag["last_v"], ag["nonterminal"], lc.gamma, lc.gae_lambda)
        entropy = model.actor.entropy(feats) if lc.entropy_coef else None
        a2c, stats = L.a2c_loss(logp, values, adv, ret, lc.value_coef, entropy, lc.entropy_coef)
        total = a2c
        stats.update(disc_loss=d_bce.item(), disc_acc_agent=acc_ag, disc_acc_expert=acc_ex,
                     gail_reward=reward.mean().item(), policy_std=model.actor.log_std.exp().mean().item())

        # ---- L^IM: D's loss with the belief attached (D itself frozen here)
        if model.belief is not None and not agnostic and model.cfg.disc_reads_belief and lc.imitation_coef:
            for p in model.disc_parameters():
                p.requires_grad_(False)
            lim = model.disc(model.disc_features(b, db, both["obs_in"], False), both["act"], detach_action_encoding=True)
            for p in model.disc_parameters():
                p.requires_grad_(True)
            im = L.belief_imitation_loss(lim[:, :B], lim[:, B:], lab_ag, lab_ex)
            total = total + lc.imitation_coef * im
            stats["imitation_loss"] = im.item()

        # ---- 1-step regularizers on on-policy and expert streams
        if model.reg is not None and lc.onpolicy_reg and 1 in self.horizons:
            for k in ("next_obs", "prev_obs", "obs"):
                both[k] = torch.cat([ag[k], ex[k]], 1)
            flat_b, w = b.reshape(-1, b.shape[-1]), self._onestep_windows(both)
            count = lc.reg_mask_mean == "all"
            if lc.onpolicy_reg_mean == "all_rows":
                terms = {"onpolicy": L.regularizer_losses(model, flat_b, w, 1, self._reg_target(), count_masked=count)}
            else:
                is_agent = (torch.arange(b.shape[1], device=self.device) < B).expand(c, -1).reshape(-1)
                terms = L.regularizer_losses(model, flat_b, w, 1, self._reg_target(),
                                             groups={"agent": is_agent, "expert": ~is_agent}, count_masked=count)
            for name, group in terms.items():
                for k, v in group.items():
                    total = total + lc.reg_coef * v
                    stats[f"reg_{name}_{k}"] = v.item()
        self._check_finite(total, stats)
        self.model_opt.zero_grad(set_to_none=True)
        total.backward()
        stats["grad_norm"] = self._clip(self._clipped_params())
        self.model_opt.step()
        if lc.imitation_disc == "pre_update":
            self.disc_opt.step()

        # ---- off-policy regularization on replayed agent episodes
        if self.use_replay and len(self.replay) >= r.replay_streams:
            for _ in range(r.offpolicy_updates):
                stats.update(self._offpolicy_update())
        return stats

    def _clipped_params(self) -> list:
        """The parameters whose gradients share one norm clip: the model's, and D's too when joint
        (in the off-policy step D's gradients are then those of this iteration's D loss, as in the
        2018 code, which did not zero them there)."""
        if self.cfg.loss.grad_clip == "joint":
            return self.model_params + self.disc_params
        return self.model_params

    def _clip(self, params) -> float:
        """Clip the gradients' joint norm at loss.max_grad_norm; returns the norm before clipping."""
        return float(torch.nn.utils.clip_grad_norm_([p for p in params if p.grad is not None],
                                                    self.cfg.loss.max_grad_norm, foreach=True))

    def _offpolicy_update(self) -> dict:
        cfg, model, lc = self.cfg, self.model, self.cfg.loss
        c = cfg.rollout.rollout_len
        src = self.replay.episodes
        raw = self.replay_streams.next_batch(src, c, self.horizons)
        for n in self.horizons:
            w = raw[f"win{n}"]
            w["fwd_obs"] = self.norm(w["fwd_obs"]) * w["fwd_mask"][..., None]
            w["inv_obs"] = self.norm(w["inv_obs"]) * w["inv_mask"][..., None]
        bt = to_torch(self._normed(raw, ("obs",)), self.device)
        b = self.replay_carry.unroll(model.belief, bt["obs"], bt["prev_act"], bt["first"]).reshape(-1, model.cfg.belief_dim)
        tf, total, stats = self._reg_target(), 0.0, {}
        for n in self.horizons:
            w = {k: v.reshape(-1, *v.shape[2:]) for k, v in bt[f"win{n}"].items()}
            w["fwd_mask"], w["inv_mask"] = w["fwd_mask"] > 0.5, w["inv_mask"] > 0.5
            for k, v in L.regularizer_losses(model, b, w, n, tf, count_masked=lc.reg_mask_mean == "all").items():
                total = total + lc.reg_coef * v
                stats[f"reg_replay_{k}"] = v.item()
        self._check_finite(total, stats)
        self.model_opt.zero_grad(set_to_none=True)
        total.backward()
        stats["grad_norm_replay"] = self._clip(self._clipped_params())
        self.model_opt.step()
        return stats

    def _check_finite(self, loss, stats) -> None:
        if not torch.isfinite(loss):
            bad = [k for k, v in stats.items() if not np.isfinite(v)]
            raise NonFiniteError(f"non-finite loss at update {self.update} (agent step {self.agent_steps}): "
                                 f"{', '.join(bad) or 'total'}; the last good checkpoint in {self.out} is kept")

    def _set_lr(self) -> float:
        frac = 1.0 - self.update / self.total_updates if self.cfg.optim.linear_decay else 1.0
        for opt, lr in ((self.model_opt, self.cfg.optim.lr), (self.disc_opt, self.cfg.optim.disc_lr)):
            for g in opt.param_groups:
                g["lr"] = lr * frac
        return self.cfg.optim.lr * frac

    # ------------------------------------------------------------ evaluation
    @torch.no_grad()
    def evaluate(self, episodes: int, deterministic: bool, seed: int = 10_000) -> dict:
        """True task return of `episodes` separate seeded episodes (run side by side)."""
        return evaluate_model(self.model, self.env_id, self.obs_rms, self.cfg.rollout.obs_clip, episodes,
                              deterministic, seed)

    # ------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        return {
            "config": self.cfg.to_dict(), "model": self.model.state_dict(), "model_opt": self.model_opt.state_dict(),
            "disc_opt": self.disc_opt.state_dict(),
            "obs_rms": {"mean": self.obs_rms.mean, "var": self.obs_rms.var, "count": self.obs_rms.count},
            "replay": self.replay.state(), "replay_streams": self.replay_streams.state(),
            "expert_streams": self.expert_streams.state(),
            "expert_obs_stack": None if self.expert_obs_stack is None else self.expert_obs_stack.past,
            "carry": {k: getattr(self, k).state() for k in ("expert_carry", "replay_carry", "disc_expert_carry")},
            "rng": {"numpy": self.rng.bit_generator.state, "torch_gen": self.gen.get_state(),
                    "torch": torch.get_rng_state(), "python": random.getstate(), "np_global": np.random.get_state()},
            "counters": {"update": self.update, "agent_steps": self.agent_steps, "episodes_done": self.episodes_done,
                         "elapsed": self.elapsed, "bc_samples": self.bc_samples},
            "latest_returns": self.latest_returns.copy(),
            "episode_returns": list(self.episode_returns), "evals": self.evals, "commit": self.commit,
        }

    def save_checkpoint(self) -> None:
        state = self.state_dict()
        atomic_write(self.out / CKPT, lambda p: torch.save(state, p, pickle_protocol=pickle.HIGHEST_PROTOCOL))

    def load_checkpoint(self, path: Path) -> None:
        try:
            # onto the CPU: random-number states must stay CPU tensors; parameters, optimizer
            # states and carried beliefs are moved to the run's device as they are loaded
            s = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as e:  # a checkpoint is written atomically, so this is a foreign or damaged file
            raise ValueError(f"cannot read checkpoint {path}: {type(e).__name__}: {e}") from e
        saved, now = migrate(s["config"]), self.cfg.to_dict()
        diff = [f"{sec}.{k}: {saved[sec][k]!r} in the checkpoint, {now[sec][k]!r} now"
                for sec in ("model", "loss", "optim", "rollout") for k in now[sec] if saved[sec].get(k) != now[sec][k]]
        diff += [f"{k}: {saved[k]!r} in the checkpoint, {now[k]!r} now" for k in ("algo", "task", "seed", "demos_path")
                 if saved.get(k) != now[k]]
        if saved["run"]["timesteps"] != now["run"]["timesteps"]:  # the learning-rate schedule depends on it
            diff.append(f"run.timesteps: {saved['run']['timesteps']} in the checkpoint, {now['run']['timesteps']} now")
        if diff:
            raise ValueError(f"--resume with a different configuration than the run in {path.parent}: " + "; ".join(diff))
        self.model.load_state_dict(s["model"])
        self.model_opt.load_state_dict(s["model_opt"])
        self.disc_opt.load_state_dict(s["disc_opt"])
        self.obs_rms.mean, self.obs_rms.var, self.obs_rms.count = (s["obs_rms"][k] for k in ("mean", "var", "count"))
        self.replay.load(s["replay"])
        self.replay_streams.load(s["replay_streams"])
        self.expert_streams.load(s["expert_streams"])
        if self.expert_obs_stack is not None and s.get("expert_obs_stack") is not None:
            self.expert_obs_stack.past = s["expert_obs_stack"]
        for k, v in s["carry"].items():
            getattr(self, k).load(v)
        self.rng.bit_generator.state = s["rng"]["numpy"]
        self.gen.set_state(s["rng"]["torch_gen"])
        torch.set_rng_state(s["rng"]["torch"])
        random.setstate(s["rng"]["python"])
        np.random.set_state(s["rng"]["np_global"])
        cnt = s["counters"]
        self.update, self.agent_steps, self.episodes_done, self.elapsed = (cnt[k] for k in ("update", "agent_steps", "episodes_done", "elapsed"))
        self.bc_samples = cnt.get("bc_samples", 0)
        self.episode_returns = deque(s["episode_returns"], maxlen=100)
        if "latest_returns" in s:
            self.latest_returns = np.asarray(s["latest_returns"], float).copy()
        self.evals = s["evals"]
        # Environments cannot be checkpointed mid-episode: they restart, seeded from the update count.
        self._reset_envs(seed=self.cfg.seed * 1000 + 7919 * self.update, update_rms=False)

    # ------------------------------------------------------------ the loop
    def train(self, resume: bool = False) -> dict:
        from torch.utils.tensorboard import SummaryWriter
        from tqdm import tqdm

        run = self.cfg.run
        self.out.mkdir(parents=True, exist_ok=True)
        ck = self.out / CKPT
        if ck.exists() and not resume:
            raise FileExistsError(f"{self.out} already holds a run; pass --resume to continue it or choose another --out")
        if resume and ck.exists():
            self.load_checkpoint(ck)
            print(f"resumed from {ck} at agent step {self.agent_steps} (update {self.update})")
        write_json(self.out / "config.json", {"config": self.cfg.to_dict(), "commit": self.commit})
        writer = SummaryWriter(str(self.out / "tb"))
        csv_path = self.out / "metrics.csv"
        fields = None
        if csv_path.exists():
            with open(csv_path) as f:
                rows = list(csv.DictReader(f))
            fields = list(rows[0].keys()) if rows else None
            # drop rows logged after the checkpoint (they will be logged again)
            kept = [row for row in rows if int(row["update"]) <= self.update]
            with open(csv_path, "w", newline="") as f:
                if fields:
                    w = csv.DictWriter(f, fields)
                    w.writeheader()
                    w.writerows(kept)
        last_ckpt = time.time()
        t_start, steps_start = time.time(), self._progress()
        next_eval = (self._progress() // run.eval_every + 1) * run.eval_every if run.eval_every else None
        bar = tqdm(total=run.timesteps, initial=self._progress(), unit="step", disable=not run.progress,
                   dynamic_ncols=True, smoothing=0.05)
        stop = {"now": False}
        # SIGTERM and Ctrl-C finish the current update, write a checkpoint and exit cleanly
        handlers = {}
        if threading.current_thread() is threading.main_thread():  # signals can only be set there
            for sig in (signal.SIGTERM, signal.SIGINT):
                handlers[sig] = signal.signal(sig, lambda *_: stop.update(now=True))
        try:
            while self._progress() < run.timesteps and not stop["now"]:
                lr = self._set_lr()
                t0 = time.time()
                stats = self._iteration()
                self.update += 1
                self.elapsed += time.time() - t0
                bar.update(self.steps_per_update)
                if self.update % run.log_every == 0:
                    sps = (self._progress() - steps_start) / max(time.time() - t_start, 1e-9)
                    ret = float(np.mean(list(self.episode_returns)[-10:])) if self.episode_returns else float("nan")
                    row = {"update": self.update, "agent_steps": self.agent_steps, "bc_samples": self.bc_samples,
                           "paper_timesteps": paper_timesteps(self.agent_steps, self.cfg), "lr": lr,
                           "train_return": ret, "paper_return": self._paper_return(),
                           "episodes": self.episodes_done, "steps_per_s": sps,
                           "replay_episodes": len(self.replay), **stats}
                    if fields is None:
                        fields = list(row.keys()) + ["eval_return_stochastic", "eval_return_deterministic"]
                        with open(csv_path, "w", newline="") as f:
                            csv.DictWriter(f, fields).writeheader()
                    row.setdefault("eval_return_stochastic", "")
                    row.setdefault("eval_return_deterministic", "")
                    if next_eval is not None and self._progress() >= next_eval:
                        ev = self._eval_and_record()
                        row["eval_return_stochastic"] = ev["stochastic"]["return_mean"]
                        row["eval_return_deterministic"] = ev["deterministic"]["return_mean"]
                        next_eval += run.eval_every
                    with open(csv_path, "a", newline="") as f:
                        csv.DictWriter(f, fields, extrasaction="ignore").writerow(row)
                    for k, v in row.items():
                        if isinstance(v, (int, float)) and k != "update" and np.isfinite(v):
                            writer.add_scalar(k, v, self.agent_steps)
                    bar.set_postfix(ret=f"{ret:.0f}", sps=f"{sps:.0f}", D=f"{stats['disc_acc_agent']:.2f}/{stats['disc_acc_expert']:.2f}")
                    self._check_params()
                if time.time() - last_ckpt > run.checkpoint_minutes * 60:
                    self.save_checkpoint()
                    last_ckpt = time.time()
        finally:
            for sig, h in handlers.items():
                signal.signal(sig, h)
            bar.close()
        self.save_checkpoint()
        if stop["now"]:
            print(f"stopped at agent step {self.agent_steps}; checkpoint written to {self.out / CKPT}; "
                  f"continue with the same command and --resume")
            writer.close()
            return {}
        summary = self.finish()
        writer.close()
        return summary

    def _paper_return(self) -> float:
        """The paper's reported metric: the mean over the agent environments of each one's latest
        finished training episode (stochastic policy, true reward); NaN before any has finished."""
        done = self.latest_returns[np.isfinite(self.latest_returns)]
        return float(done.mean()) if len(done) else float("nan")

    def _eval_and_record(self) -> dict:
        run = self.cfg.run
        ev = {"agent_steps": self.agent_steps,
              "stochastic": self.evaluate(run.eval_episodes, deterministic=False),
              "deterministic": self.evaluate(run.eval_episodes, deterministic=True)}
        self.evals.append(ev)
        return ev

    def _check_params(self) -> None:
        for name, p in self.model.named_parameters():
            if not torch.isfinite(p).all():
                raise NonFiniteError(f"non-finite parameter {name} at update {self.update}; "
                                     f"the last good checkpoint in {self.out} is kept")

    def finish(self) -> dict:
        """Final evaluation (run.final_eval_episodes on seeds training never uses), final weights and
        summary.json."""
        run = self.cfg.run
        final = {"agent_steps": self.agent_steps, "episodes": run.final_eval_episodes, "seed": run.final_eval_seed,
                 "stochastic": self.evaluate(run.final_eval_episodes, False, run.final_eval_seed),
                 "deterministic": self.evaluate(run.final_eval_episodes, True, run.final_eval_seed)}
        save_policy(self.out / "model.pt", self)
        recent = list(self.episode_returns)[-10:]
        st, de = final["stochastic"], final["deterministic"]
        summary = {
            "algo": self.cfg.algo, "task": self.cfg.task, "seed": self.cfg.seed, "agent_steps": self.agent_steps,
            "bc_samples": self.bc_samples,
            "paper_timesteps": paper_timesteps(self.agent_steps, self.cfg),
            "final_return_mean": st["return_mean"], "final_return_std": st["return_std"],
            "final_return_sem": st["return_std"] / math.sqrt(max(st["episodes"] - 1, 1)),
            "final_return_deterministic_mean": de["return_mean"], "final_return_deterministic_std": de["return_std"],
            "eval_episodes": run.final_eval_episodes, "eval_seed": run.final_eval_seed,
            "paper_return_last1pct": self._paper_metric_tail(0.01),
            "train_return_last10": float(np.mean(recent)) if recent else None,
            "expert_return": self.expert_return, "train_seconds": self.elapsed,
            "agent_steps_per_s": self.agent_steps / max(self.elapsed, 1e-9) if not self.bc else None,
            "commit": self.commit, "config": self.cfg.to_dict(), "final_eval": final, "evals": self.evals,
        }
        write_json(self.out / "summary.json", summary)
        print(f"final return ({run.final_eval_episodes} episodes, seeds from {run.final_eval_seed}): stochastic "
              f"{summary['final_return_mean']:.1f} +- {summary['final_return_std']:.1f}, deterministic "
              f"{summary['final_return_deterministic_mean']:.1f} (expert {self.expert_return:.1f})")
        return summary

    def _paper_metric_tail(self, frac: float) -> float | None:
        """Mean of the logged paper metric over the last ``frac`` of training (metrics.csv rows)."""
        path = self.out / "metrics.csv"
        if not path.exists():
            return None
        with open(path) as f:
            rows = [r for r in csv.DictReader(f) if r.get("paper_return") not in (None, "", "nan")]
        start = self._progress() * (1 - frac)
        vals = [float(r["paper_return"]) for r in rows if int(r["agent_steps"]) >= start]
        return float(np.mean(vals)) if vals else None


def save_policy(path: Path, tr: Trainer) -> None:
    """The final weights and what evaluation needs (no optimizer, no replay)."""
    state = {"config": tr.cfg.to_dict(), "model": tr.model.state_dict(), "obs_dim": tr.obs_dim, "act_dim": tr.act_dim,
             "stack": tr.stack,
             "obs_rms": {"mean": tr.obs_rms.mean, "var": tr.obs_rms.var, "count": tr.obs_rms.count}}
    atomic_write(path, lambda p: torch.save(state, p))


def load_policy(path: str | Path):
    s = torch.load(path, map_location="cpu", weights_only=False)
    cfg = TrainConfig.from_dict(s["config"])
    st = s.get("stack", 1)
    model = BMILModel(cfg.model, s["obs_dim"], s["act_dim"], stack_dim=s["obs_dim"] * st if st > 1 else None)
    model.load_state_dict(s["model"])
    rms = RunningMeanStd(shape=(s["obs_dim"],))
    rms.mean, rms.var, rms.count = s["obs_rms"]["mean"], s["obs_rms"]["var"], s["obs_rms"]["count"]
    return cfg, model, rms


def evaluate_model(model, env_name: str, obs_rms, obs_clip: float, episodes: int, deterministic: bool,
                   seed: int = 10_000) -> dict:
    """True task return of `episodes` separate seeded episodes."""
    from bmil.algos.agent import run_episodes

    return run_episodes(model, env_name, obs_rms, obs_clip, episodes, deterministic, seed)
