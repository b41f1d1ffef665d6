"""The fidelity options of the 2018 code (config.py, loss.* and rollout.*): each does what its
comment says, checked on one update or a hand-built example."""

import math

import numpy as np
import pytest
import torch

import bmil.algos.update as U
from bmil.algos import losses as L
from bmil.algos.carry import BeliefCarry
from bmil.algos.collector import AgentCollector
from bmil.algos.config import ConfigError
from bmil.algos.normalizer import ObsNormalizer
from bmil.algos.presets import make_config, override
from bmil.algos.sources import ExpertSource
from bmil.algos.streams import EpisodeStreams
from bmil.algos.trainer import Trainer
from bmil.algos.update import Updater
from bmil.nets.model import BMILModel

TASK = "InvertedPendulum-P"


def trainer(tmp_path, **sets):
    cfg = make_config("bmil", TASK, 0, progress=False, eval_every=0)
    override(cfg, ["rollout.num_envs=4", "rollout.num_expert_streams=2", "rollout.replay_streams=30",
                   "rollout.num_demos=5"] + [f"{k}={v}" for k, v in sets.items()])
    return Trainer(cfg, tmp_path)


def snapshot(params):
    return [p.detach().clone() for p in params]


# ---------------------------------------------------------------- gradient clipping
class ClipSpy:
    """Records each clip_grad_norm_ call: the parameters, their gradients before and after, and the
    norm computed here from the gradients it was given."""

    def __init__(self, monkeypatch):
        self.calls = []
        real = torch.nn.utils.clip_grad_norm_

        def spy(params, max_norm, **kw):
            params = list(params)
            before = [p.grad.clone() for p in params]
            norm = float(torch.sqrt(sum((g.double() ** 2).sum() for g in before)))
            out = real(params, max_norm, **kw)
            self.calls.append({"ids": {id(p) for p in params}, "params": params, "before": before, "norm": norm,
                               "max": max_norm, "after": [p.grad.clone() for p in params]})
            return out

        monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", spy)


@pytest.mark.parametrize("clip", ["joint", "model"])
def test_grad_clip(tmp_path, monkeypatch, clip):
    tr = trainer(tmp_path, **{"loss.grad_clip": clip, "loss.max_grad_norm": 0.001})  # always clipped
    up = tr.updater
    disc, model = {id(p) for p in tr.model.disc_parameters()}, {id(p) for p in tr.model.model_parameters()}
    assert ({id(p) for p in up._clipped_params()} == (model | disc if clip == "joint" else model))
    spy = ClipSpy(monkeypatch)
    d_before = snapshot(tr.model.disc_parameters())
    stats = tr.update()
    call = spy.calls[0]  # the on-policy step's (replay has not started)
    assert len(spy.calls) == 1 and "grad_norm_replay" not in stats
    with_grad = {id(p) for p in tr.model.parameters() if p.grad is not None}
    assert call["ids"] == with_grad & (model | disc if clip == "joint" else model)  # those that have gradients
    assert disc <= with_grad and len(call["ids"] & model) > 10
    # the reported norm is the joint one before clipping, and every gradient is scaled by the same factor
    assert stats["grad_norm"] == pytest.approx(call["norm"], rel=1e-5)
    # each part's norm before the clip, beside the joint one: the model's and D's (D's unclipped when "model")
    pre = dict(zip((id(p) for p in call["params"]), call["before"]))
    norm_of = lambda gs: float(torch.sqrt(sum((g.double() ** 2).sum() for g in gs)))
    assert stats["grad_norm_model"] == pytest.approx(norm_of([pre[i] for i in call["ids"] & model]), rel=1e-5)
    d_pre = [pre[id(p)] if clip == "joint" else p.grad for p in tr.model.disc_parameters()]
    assert stats["grad_norm_disc"] == pytest.approx(norm_of(d_pre), rel=1e-5) and stats["grad_norm_disc"] > 0
    if clip == "joint":
        assert stats["grad_norm"] == pytest.approx(math.hypot(stats["grad_norm_model"], stats["grad_norm_disc"]),
                                                   rel=1e-5)
    coef = min(1.0, call["max"] / (call["norm"] + 1e-6))
    assert coef < 1e-2
    for b, a in zip(call["before"], call["after"]):
        torch.testing.assert_close(a, b * coef)
    # D stepped with the gradient it held at its step: clipped when joint, its own when not
    d_grads = {id(p): p.grad for p in tr.model.disc_parameters()}
    by_id = dict(zip((id(p) for p in call["params"]), call["after"]))
    for p in tr.model.disc_parameters():
        if clip == "joint":
            torch.testing.assert_close(d_grads[id(p)], by_id[id(p)], rtol=0, atol=0)
        else:
            assert id(p) not in by_id
    assert any(not torch.equal(a, b) for a, b in zip(d_before, tr.model.disc_parameters()))
    if clip == "model":  # D's gradient unclipped: its norm is far above max_grad_norm
        dn = float(torch.sqrt(sum((p.grad.double() ** 2).sum() for p in tr.model.disc_parameters())))
        assert dn > 10 * 0.001


# ---------------------------------------------------------------- which D the belief's L^IM reads
@pytest.mark.parametrize("clip, disc", [("joint", "pre_update"), ("model", "pre_update"), ("model", "post_update")])
def test_imitation_reads_d_before_or_after_its_step(tmp_path, monkeypatch, clip, disc):
    tr = trainer(tmp_path, **{"loss.grad_clip": clip, "loss.imitation_disc": disc})
    start = snapshot(tr.model.disc.parameters())
    names = [n for n, _ in tr.model.disc.named_parameters()]
    seen = []
    real = U.functional_call

    def spy(module, params, *a, **k):
        assert module is tr.model.disc
        seen.append([params[n].clone() for n in names])  # detached views share D's storage
        live = list(tr.model.disc.parameters())  # what it reads is D's current weights, detached
        assert all(torch.equal(x, y) and not params[n].requires_grad for x, y, n in zip(seen[-1], live, names))
        return real(module, params, *a, **k)

    monkeypatch.setattr(U, "functional_call", spy)
    stats = tr.update()
    assert len(seen) == 1 and "imitation_loss" in stats
    unchanged = all(torch.equal(x, y) for x, y in zip(seen[0], start))
    assert unchanged == (disc == "pre_update")
    assert any(not torch.equal(x, y) for x, y in zip(start, tr.model.disc.parameters()))  # D stepped either way


# ---------------------------------------------------------------- truncated BPTT
@pytest.mark.parametrize("mode, want", [("sawtooth", [1, 2, 3, 1, 2, 3, 1]), ("sliding", [1, 2, 3, 3, 3, 3, 3])])
def test_tbptt_history_lengths(tmp_path, mode, want):
    """The windows that rollout.tbptt_graph="rerun" stores and re-runs ("kept" stores none)."""
    tr = trainer(tmp_path, **{"rollout.tbptt": mode, "rollout.tbptt_updates": 3, "rollout.tbptt_graph": "rerun"})
    agent, expert = [], []
    for _ in want:
        tr.update()
        agent.append(len(tr.collector.carry.hist))
        expert.append(len(tr.expert.carry.hist))
    assert agent == want and expert == want


class LinearBelief(torch.nn.Module):
    """h_{t+1} = h_t W^T + x_t: the gradients of a kept graph can be written down by hand."""

    def __init__(self, W):
        super().__init__()
        self.W = torch.nn.Parameter(W.clone())

    def initial_state(self, B, device=None):
        return torch.zeros(B, self.W.shape[0], dtype=self.W.dtype)

    def unroll(self, obs, prev_act, h, first):
        out = []
        for t in range(obs.shape[0]):
            h = h @ self.W.T + obs[t]
            out.append(h)
        return torch.stack(out), h


def _two_windows(kept: bool):
    """Window 1, an in-place weight change (as an optimizer step), window 2; the gradient of window 2's sum."""
    g = torch.Generator().manual_seed(0)
    W0, W1 = torch.randn(3, 3, generator=g, dtype=torch.float64), torch.randn(3, 3, generator=g, dtype=torch.float64)
    x1, x2 = torch.randn(1, 2, 3, generator=g, dtype=torch.float64), torch.randn(1, 2, 3, generator=g, dtype=torch.float64)
    h0 = torch.randn(2, 3, generator=g, dtype=torch.float64)
    belief = LinearBelief(W0)
    carry = BeliefCarry(belief, 2, 10, kept=kept)
    carry.state = h0
    none = torch.zeros(1, 2)
    b1 = carry.unroll(x1, none, none)
    b1.sum().backward(retain_graph=kept)
    with torch.no_grad():
        belief.W.copy_(W1)
    belief.W.grad = None
    carry.unroll(x2, none, none).sum().backward(retain_graph=kept)
    return belief.W.grad, (W0, W1, x1, h0)


def test_kept_graph_runs_backward_with_the_current_weights_and_the_activations_of_then():
    grad, (W0, W1, x1, h0) = _two_windows(kept=True)
    ones = torch.ones(2, 3, dtype=torch.float64)
    h1_then = h0 @ W0.T + x1[0]  # window 1's activation, saved under the old weights
    # L = sum(h1 W^T + x2): dL/dW = ones^T h1 (saved), dL/dh1 = ones W (the current W), into window 1: g1^T h0
    want = ones.T @ h1_then + (ones @ W1).T @ h0
    assert torch.allclose(grad, want, rtol=1e-10, atol=1e-12)
    rerun, _ = _two_windows(kept=False)  # the exact gradient of the current model re-runs window 1 with W1
    h1_now = h0 @ W1.T + x1[0]
    assert torch.allclose(rerun, ones.T @ h1_now + (ones @ W1).T @ h0, rtol=1e-10, atol=1e-12)
    assert not torch.allclose(grad, rerun, rtol=1e-3)


def test_kept_graph_is_rerun_while_the_weights_stand_still(tmp_path):
    """Without a weight change the two are one function: the same gradients over a sawtooth's windows."""
    grads = {}
    for graph in ("rerun", "kept"):
        tr = trainer(tmp_path / graph, **{"rollout.tbptt_graph": graph})
        carry, belief = tr.collector.carry, tr.model.belief
        g = torch.Generator().manual_seed(1)
        state0 = carry.state
        for k in range(3):
            obs = torch.randn(5, 4, tr.collector.obs_dim, generator=g)
            act = torch.randn(5, 4, tr.collector.act_dim, generator=g)
            first = torch.zeros(5, 4)
            belief.zero_grad(set_to_none=True)
            carry.unroll(obs, act, first).pow(2).mean().backward(retain_graph=graph == "kept")
        grads[graph] = [p.grad.clone() for p in belief.parameters()]
        assert not torch.equal(state0, tr.collector.carry.state.detach())  # the carry moved on
    for a, b in zip(grads["rerun"], grads["kept"]):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)


def test_kept_graph_lives_until_the_cut_and_a_checkpoint_holds_no_graph(tmp_path):
    tr = trainer(tmp_path, **{"rollout.tbptt_graph": "kept", "rollout.tbptt_updates": 3})
    attached = []
    for _ in range(6):
        tr.update()
        attached.append(tr.collector.carry.state.grad_fn is not None and tr.expert.carry.state.grad_fn is not None)
        assert len(tr.collector.carry.hist) == 0  # nothing is stored to re-run
    # update 3 and 6 were followed by no cut yet: the cut comes before the next update's unroll
    assert attached == [True] * 6
    tr.cut_if_due()  # at update 6, a multiple of 3
    assert tr.collector.carry.state.grad_fn is None and tr.expert.carry.state.grad_fn is None
    for _ in range(2):
        tr.update()
    assert tr.collector.carry.state_dict()["state"].grad_fn is None


def test_kept_graph_is_the_sawtooths_and_sliding_windows_need_rerun(tmp_path):
    cfg = make_config("bmil", TASK, 0, progress=False, eval_every=0)
    assert cfg.rollout.tbptt_graph == "kept" and cfg.rollout.keeps_graph  # the 2018 code's, the default
    with pytest.raises(ConfigError, match="rollout.tbptt='sliding' re-runs the last 10 windows with the current "
                                          "weights, while rollout.tbptt_graph='kept'"):
        override(cfg, ["rollout.tbptt=sliding"])
    # detaching every update is one behaviour under either value: allowed, and no graph is kept
    tr = trainer(tmp_path, **{"rollout.tbptt": "sliding", "rollout.tbptt_updates": 1})
    assert not tr.cfg.rollout.keeps_graph and not tr.updater.retain
    tr.update()
    assert tr.collector.carry.state.grad_fn is None


# ---------------------------------------------------------------- expert partitions
def _fake_episodes(n, rng):
    """n episodes whose observations all hold the episode's index (lengths 1 to 4)."""
    out = []
    for k in range(n):
        T = int(rng.integers(1, 5))
        out.append((np.full((T + 1, 1), float(k), np.float32), np.zeros((T, 1), np.float32)))
    return out


@pytest.mark.parametrize("partition", [True, False])
def test_expert_partition(partition):
    rng = np.random.default_rng(0)
    B, source = 3, _fake_episodes(10, rng)
    streams = EpisodeStreams(B, np.random.default_rng(1), partition=partition)
    played = [set() for _ in range(B)]
    for _ in range(60):
        obs = streams.next_batch(source, 5)["obs"]  # (5, B, 1)
        for i in range(B):
            played[i] |= set(int(x) for x in obs[:, i, 0])
        for i in range(B):
            played[i].add(next(k for k, e in enumerate(source) if e is streams.cur[i]))
    if partition:  # stream i plays demonstrations i, i + B, i + 2B, ... and all of them
        assert played == [set(range(i, 10, B)) for i in range(B)]
    else:
        assert any(p - set(range(i, 10, B)) for i, p in enumerate(played))
        assert set().union(*played) == set(range(10))
    # fewer demonstrations than streams: stream i plays demonstration i mod n
    few = EpisodeStreams(B, np.random.default_rng(1), partition=True)
    obs = np.concatenate([few.next_batch(source[:2], 5)["obs"] for _ in range(10)])
    assert [set(obs[:, i, 0].astype(int)) for i in range(B)] == [{0}, {1}, {0}]


def test_expert_source_follows_the_config(tmp_path):
    for value in (True, False):
        cfg = make_config("bmil", TASK)
        override(cfg, [f"rollout.expert_partition={str(value).lower()}"])
        model = BMILModel(cfg.model, 2, 1)
        demos = _fake_episodes(4, np.random.default_rng(0))
        src = ExpertSource(cfg, [(o.repeat(2, 1), a) for o, a in demos], np.random.default_rng(0),
                           ObsNormalizer(2, 10.0), model, "cpu")
        assert src.streams.partition is value


# ---------------------------------------------------------------- the 1-step regularizers
def _updater(**sets):
    cfg = make_config("bmil", TASK)
    override(cfg, [f"{k}={v}" for k, v in sets.items()])
    return Updater(cfg, BMILModel(cfg.model, 2, 1), torch.device("cpu"), torch.Generator().manual_seed(0))


def _onestep_batch(c=2, B=3):
    g = torch.Generator().manual_seed(0)
    r = lambda *s: torch.randn(*s, generator=g)
    return {"first": torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), "obs": r(c, B, 2), "prev_obs": r(c, B, 2),
            "next_obs": r(c, B, 2), "act": r(c, B, 1), "prev_act": r(c, B, 1)}


@pytest.mark.parametrize("mode", ["first_obs", "mask"])
def test_inverse_target_at_an_episode_start(mode):
    b = _onestep_batch()
    w = _updater(**{"loss.inverse_first": mode}).losses.onestep_windows(b)
    f = lambda x: x.reshape(-1, *x.shape[2:])
    start = f(b["first"]) > 0.5
    assert start.tolist() == [True, False, False, False, True, False]
    assert torch.equal(w["fwd_obs"], f(b["next_obs"])) and torch.equal(w["fut_acts"][:, 0], f(b["act"]))
    assert w["fwd_mask"].all()
    # inside an episode: the previous observation from the previous action, in both modes
    assert torch.equal(w["inv_obs"][~start], f(b["prev_obs"])[~start])
    assert torch.equal(w["past_acts"][~start, 0], f(b["prev_act"])[~start])
    if mode == "first_obs":  # o_0 itself from a_{-1} = 0, counted
        assert torch.equal(w["inv_obs"][start], f(b["obs"])[start])
        assert (w["past_acts"][start] == 0).all() and w["inv_mask"].all()
    else:
        assert w["inv_mask"].tolist() == (~start).tolist()


def test_masked_mean_counts_masked_entries_or_not():
    pred, tgt = torch.zeros(3, 2), torch.tensor([[1.0, 1.0], [100.0, 100.0], [1.0, 1.0]])
    mask = torch.tensor([True, False, True])
    assert L.masked_mse(pred, tgt, mask).item() == pytest.approx(1.0)  # "valid": over the 2 valid rows
    assert L.masked_mse(pred, tgt, mask, rows=torch.ones(3, dtype=torch.bool)).item() == pytest.approx(2 / 3)  # "all"
    group = torch.tensor([True, True, False])  # a group's mean counts its own rows
    assert L.masked_mse(pred, tgt, mask & group, rows=group).item() == pytest.approx(1 / 2)
    assert L.masked_mse(pred, tgt, torch.zeros(3, dtype=torch.bool)).item() == 0.0
    assert _updater(**{"loss.reg_mask_mean": "all"}).losses.count_masked is True
    assert _updater(**{"loss.reg_mask_mean": "valid"}).losses.count_masked is False


def test_onpolicy_regularizer_mean(tmp_path):
    """all_rows: one mean over the 4 x 5 agent and 2 x 5 expert rows; per_stream: one for each. On the
    same first update (same seed, nothing stepped yet) the first is the row-weighted mean of the two."""
    one = trainer(tmp_path / "a", **{"loss.onpolicy_reg_mean": "all_rows"}).update()
    two = trainer(tmp_path / "b", **{"loss.onpolicy_reg_mean": "per_stream"}).update()
    terms = ("forward_1", "inverse_1", "action_1")
    assert {k for k in one if k.startswith("reg_")} == {f"reg_onpolicy_{t}" for t in terms}
    assert {k for k in two if k.startswith("reg_")} == {f"reg_{s}_{t}" for s in ("agent", "expert") for t in terms}
    for t in terms:
        pooled = (20 * two[f"reg_agent_{t}"] + 10 * two[f"reg_expert_{t}"]) / 30
        assert one[f"reg_onpolicy_{t}"] == pytest.approx(pooled, rel=1e-5)
    assert one["disc_loss"] == two["disc_loss"]  # the same update up to the regularizers


# ---------------------------------------------------------------- the paper's metric
def test_paper_return_is_the_mean_of_each_environments_latest_episode():
    col = object.__new__(AgentCollector)
    col.latest_returns = np.array([np.nan, 10.0, np.nan, 20.0])
    assert col.paper_return() == 15.0
    col.latest_returns = np.full(3, np.nan)
    assert np.isnan(col.paper_return())


def test_latest_returns_follow_each_environment(tmp_path, monkeypatch):
    tr = trainer(tmp_path)
    col = tr.collector
    real = col._bookkeep
    running, latest = np.zeros(4), np.full(4, np.nan)

    def spy(rew, done, *a):
        running[:] += rew
        latest[done] = running[done]
        running[done] = 0.0
        return real(rew, done, *a)

    monkeypatch.setattr(col, "_bookkeep", spy)
    for _ in range(6):
        col.collect()
    assert np.isfinite(latest).sum() >= 2  # some environments have finished episodes, maybe not all
    np.testing.assert_array_equal(col.latest_returns, latest)
    assert col.paper_return() == pytest.approx(np.nanmean(latest))
