"""Each preset's defining property, on the built model and one short update."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from bmil.algos.presets import PRESETS, make_config, override
from bmil.algos.trainer import Trainer

TASK = "InvertedPendulum-P"
OBS, ACT, H = 2, 1, 256


def build(algo, tmp_path, task=TASK):
    cfg = make_config(algo, task, 0, progress=False, eval_every=0)
    override(cfg, ["rollout.num_envs=3", "rollout.num_expert_streams=2", "rollout.replay_streams=1", "rollout.num_demos=3"])
    tr = Trainer(cfg, tmp_path / algo)
    # two short replayed episodes so the off-policy update runs too
    import numpy as np
    for T in (15, 20) if tr.replay is not None else ():
        tr.replay.add(np.random.randn(T + 1, tr.obs_dim).astype(np.float32), np.random.randn(T, tr.act_dim).astype(np.float32))
    return tr


def grads_after(tr):
    """Which parts move in one iteration."""
    parts = {name: [p.detach().clone() for p in getattr(tr.model, name).parameters()]
             for name in ("belief", "actor", "critic", "disc", "disc_belief", "reg") if getattr(tr.model, name) is not None}
    stats = tr.update()
    moved = {name: any(not torch.equal(a, b) for a, b in zip(ps, getattr(tr.model, name).parameters()))
             for name, ps in parts.items()}
    return moved, stats


def reg_terms(stats):
    return {k.split("_", 2)[2] for k in stats if k.startswith("reg_")}


def test_every_issue_preset_is_listed():
    want = {"gail", "gail-stack", "gail-rf", "gail-rr", "bmil", "bmil-noreg", "task-agnostic", "bmil-forward",
            "bmil-inverse", "bmil-action", "bmil-k1", "bmil-k1-10", "bmil-encoding", "gail-mdp"}
    assert want <= set(PRESETS)
    out = subprocess.run([sys.executable, "-m", "bmil.cli", "algos", "--json"], capture_output=True, text=True, check=True)
    listed = {r["name"]: r["description"] for r in json.loads(out.stdout)}
    assert want <= set(listed) and all(listed.values())


def test_bmil(tmp_path):
    tr = build("bmil", tmp_path)
    m = tr.model
    assert m.actor.body[0].in_features == H + OBS and m.disc.body[0].in_features == H + OBS + 64
    moved, stats = grads_after(tr)
    assert all(moved.values())
    assert reg_terms(stats) >= {f"{t}_{n}" for t in ("forward", "inverse", "action") for n in (1, 6)}
    assert "imitation_loss" in stats


def test_gail(tmp_path):
    tr = build("gail", tmp_path)
    m = tr.model
    assert m.belief is None and m.reg is None and m.disc_belief is None
    assert m.actor.body[0].in_features == OBS and m.disc.body[0].in_features == OBS + 64
    moved, stats = grads_after(tr)
    assert moved["actor"] and moved["disc"] and not reg_terms(stats) and "imitation_loss" not in stats


def test_gail_stack(tmp_path):
    tr = build("gail-stack", tmp_path)
    assert tr.model.actor.body[0].in_features == 4 * OBS and tr.model.disc.body[0].in_features == 4 * OBS + 64
    grads_after(tr)
    roll = tr.collector.collect()
    assert roll["obs_in"].shape == (5, 3, 4 * OBS)
    # the newest observation comes first; the previous one follows (within an episode)
    t = 2
    same_ep = roll["first"][t] < 0.5
    assert (roll["obs_in"][t, same_ep, OBS:2 * OBS] == roll["obs"][t - 1, same_ep]).all()
    assert (roll["obs_in"][:, :, :OBS] == roll["obs"]).all()


def test_gail_rf(tmp_path):
    tr = build("gail-rf", tmp_path)
    m = tr.model
    assert m.belief is not None and m.reg is None and not tr.use_replay
    assert m.actor.body[0].in_features == H + OBS and m.disc.body[0].in_features == OBS + 64
    moved, stats = grads_after(tr)
    assert moved["belief"]  # the recurrent policy learns from A2C
    assert "imitation_loss" not in stats and not reg_terms(stats)


def test_gail_rr(tmp_path):
    tr = build("gail-rr", tmp_path)
    m = tr.model
    assert m.disc_belief is not None and m.disc_belief is not m.belief
    assert m.disc.body[0].in_features == H + OBS + 64
    assert {id(p) for p in m.disc_belief.parameters()} <= {id(p) for p in m.disc_parameters()}
    moved, stats = grads_after(tr)
    assert moved["disc_belief"] and moved["belief"] and "imitation_loss" not in stats


def test_noreg_and_agnostic(tmp_path):
    tr = build("bmil-noreg", tmp_path)
    assert tr.model.reg is None and not tr.use_replay
    moved, stats = grads_after(tr)
    assert "imitation_loss" in stats and not reg_terms(stats)
    tr = build("task-agnostic", tmp_path)
    moved, stats = grads_after(tr)
    assert reg_terms(stats) == {"forward_1"} and "imitation_loss" not in stats


@pytest.mark.parametrize("algo,term", [("bmil-forward", "forward"), ("bmil-inverse", "inverse"), ("bmil-action", "action")])
def test_single_regularizer(tmp_path, algo, term):
    moved, stats = grads_after(build(algo, tmp_path))
    assert reg_terms(stats) == {f"{term}_1", f"{term}_6"}


@pytest.mark.parametrize("algo,horizons", [("bmil-k1", {1}), ("bmil-k1-10", {1, 11})])
def test_k_presets(tmp_path, algo, horizons):
    tr = build(algo, tmp_path)
    assert set(tr.updater.horizons) == horizons
    moved, stats = grads_after(tr)
    assert {int(t.split("_")[1]) for t in reg_terms(stats)} == horizons


def test_encoding_space(tmp_path):
    tr = build("bmil-encoding", tmp_path)
    assert tr.model.reg.fwd["1"][-1].out_features == 64  # predicts the 64-d encoding, not the observation
    moved, stats = grads_after(tr)
    assert "forward_6" in reg_terms(stats)


def test_gail_mdp_uses_full_observation(tmp_path):
    cfg = make_config("gail-mdp", "InvertedPendulum-P")
    assert cfg.task == "InvertedPendulum"
    tr = build("gail-mdp", tmp_path)
    assert tr.obs_dim == 4 and tr.model.actor.body[0].in_features == 4


@pytest.mark.parametrize("algo", ["bc", "bc-rnn"])
def test_bc(tmp_path, algo):
    tr = build(algo, tmp_path)
    assert tr.bc and (tr.model.belief is None) == (algo == "bc")
    moved, stats = grads_after(tr)
    assert moved["actor"] and not moved["disc"] and "bc_loss" in stats
    assert tr.agent_steps == 0 and tr.bc_samples == 2 * 5  # expert transitions, no environment steps


def test_ant_log_std_init_and_entropy_bonus(tmp_path):
    assert make_config("bmil", "Ant-P").model.log_std_init == -1.0
    assert make_config("bmil", "Hopper-P").model.log_std_init == 0.0
    from bmil.algos.config import ModelConfig
    from bmil.nets.model import BMILModel

    m = BMILModel(ModelConfig(log_std_init=-1.0), 3, 2)
    ent = m.actor.entropy(torch.zeros(4, 256 + 3))
    assert ent.shape == (4,) and torch.allclose(ent, torch.full((4,), 2 * (-1.0 + 0.5 * np.log(2 * np.pi * np.e))))
    cfg = make_config("bmil", TASK, 0, progress=False, eval_every=0)
    override(cfg, ["rollout.num_envs=3", "rollout.num_expert_streams=2", "rollout.num_demos=3", "loss.entropy_coef=0.01"])
    stats = Trainer(cfg, tmp_path).update()
    assert stats["entropy"] == pytest.approx(1 * (0.0 + 0.5 * np.log(2 * np.pi * np.e)), rel=1e-3)
