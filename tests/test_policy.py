"""BMILPolicy: SB3's predict convention (evaluate_policy gives bmil eval's returns), save/load,
TorchScript export, and every belief module through training, checkpoint and resume."""

import numpy as np
import pytest
import torch

from bmil.algos.evaluation import run_episodes
from bmil.algos.normalizer import ObsNormalizer
from bmil.algos.policy import BMILPolicy
from bmil.algos.presets import make_config, override
from bmil.algos.trainer import Trainer
from bmil.envs import make_env
from bmil.nets.beliefs import BELIEFS, tree_map
from bmil.nets.model import BMILModel

TASK = "InvertedPendulum-P"


def make_policy(algo="bmil", task=TASK, **sets) -> BMILPolicy:
    """An untrained policy whose actions are O(1) and depend on its belief (no trainer, no vector env)."""
    cfg = make_config(algo, task)
    override(cfg, [f"{k}={v}" for k, v in sets.items()])
    env = make_env(task)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    torch.manual_seed(0)
    model = BMILModel(cfg.model, obs_dim, act_dim)
    with torch.no_grad():
        model.actor.mean.weight.mul_(100.0)  # undo the small initial mean
    norm = ObsNormalizer(obs_dim, cfg.rollout.obs_clip)
    norm.update(np.random.default_rng(0).normal(0.1, 0.3, (500, obs_dim)))
    policy = BMILPolicy(model, norm, cfg, env.observation_space, env.action_space)
    env.close()
    return policy


def episode_observations(policy, seed=3, episodes=2):
    """The observations and episode starts of ``episodes`` back-to-back episodes acted by
    ``policy.predict`` (deterministic), with its actions."""
    env = make_env(TASK)
    obs_seq, starts, acts = [], [], []
    state = None
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        start = True
        while True:
            a, state = policy.predict(obs, state=state, episode_start=np.array([start]), deterministic=True)
            obs_seq.append(obs.astype(np.float32))
            starts.append(start)
            acts.append(a)
            obs, _, term, trunc, _ = env.step(a)
            start = False
            if term or trunc or len(acts) > 200:
                break
    env.close()
    return np.stack(obs_seq), np.array(starts), np.stack(acts)


# ---------------------------------------------------------------- SB3 convention
def test_evaluate_policy_gives_bmil_evals_returns(finished_run):
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    policy = BMILPolicy.load(finished_run)
    n, seed = 4, 321
    venv = DummyVecEnv([lambda: make_env(TASK) for _ in range(n)])
    venv.seed(seed)  # env i resets with seed + i, as in bmil eval
    per_env = {}

    def record(loc, _):
        if loc["done"]:
            per_env[loc["i"]] = float(loc["current_rewards"][loc["i"]])

    rewards, lengths = evaluate_policy(policy, venv, n_eval_episodes=n, deterministic=True,
                                       return_episode_rewards=True, warn=False, callback=record)
    venv.close()
    ours = run_episodes(policy, TASK, n, True, seed)
    assert sorted(per_env) == list(range(n)) and sorted(rewards) == sorted(per_env.values())
    np.testing.assert_allclose([per_env[i] for i in range(n)], ours["returns"], rtol=1e-6)
    assert np.mean(lengths) == ours["length_mean"]


def test_reward_terms_add_up_to_the_return():
    """Each episode's reward_* terms of the environment's info, averaged over episodes, sum to the
    mean return (Hopper: survive + forward - control)."""
    res = run_episodes(make_policy(task="Hopper-P"), "Hopper-P", 3, False, seed=5, max_steps=300)
    terms = res["reward_terms"]
    assert {"reward_forward", "reward_ctrl", "reward_survive"} <= set(terms) and terms["reward_ctrl"] < 0
    assert 0 < terms["reward_survive"] <= res["length_mean"]  # 1 per healthy step (a falling one pays 0)
    assert sum(terms.values()) == pytest.approx(res["return_mean"], rel=1e-6, abs=1e-6)


def test_predict_shapes_bounds_and_errors():
    policy = make_policy()
    space = policy.action_space
    rng = np.random.default_rng(1)
    one = rng.normal(size=2).astype(np.float32)
    a, state = policy.predict(one, deterministic=True)
    assert a.shape == (1,) and space.contains(a.astype(space.dtype))
    batch = rng.normal(0, 5, size=(6, 2))
    acts, state = policy.predict(batch)  # stochastic, float64 input
    assert acts.shape == (6, 1) and (acts >= space.low).all() and (acts <= space.high).all()
    assert (np.abs(acts) == space.high).any()  # noise of std 1 plus O(1) means: some are clipped
    for bad in (np.zeros(3), np.zeros((4, 3)), np.zeros((2, 2, 2))):
        with pytest.raises(ValueError) as e:
            policy.predict(bad)
        assert str(e.value) == f"observation of shape {bad.shape}: this policy reads (2,) or (n, 2) for task {TASK}"


def test_predict_carries_the_state_and_episode_start_resets_it():
    policy = make_policy()
    obs, _, _ = episode_observations(policy, episodes=1)
    assert len(obs) >= 4
    first, state = policy.predict(obs[0], deterministic=True)
    seq = [first]
    for o in obs[1:4]:
        a, state = policy.predict(o, state=state, deterministic=True)  # episode_start None: continuing
        seq.append(a)
    fresh = [policy.predict(o, deterministic=True)[0] for o in obs[1:4]]  # each from a new episode
    assert any(not np.allclose(a, b, rtol=0, atol=1e-6) for a, b in zip(seq[1:], fresh))  # the belief matters
    again, _ = policy.predict(obs[0], state=state, episode_start=np.array([True]), deterministic=True)
    np.testing.assert_array_equal(again, first)
    # SB3 passes episode_start as a bool array per row; a row that restarts forgets, the others carry on
    pair = np.stack([obs[0], obs[0]])
    _, st2 = policy.predict(pair, deterministic=True)
    b2, _ = policy.predict(np.stack([obs[1], obs[1]]), state=st2, episode_start=np.array([False, True]),
                           deterministic=True)
    np.testing.assert_allclose(b2[0], seq[1], rtol=1e-6)
    np.testing.assert_allclose(b2[1], fresh[0], rtol=1e-6)


def test_save_and_load(tmp_path):
    policy = make_policy("bmil", **{"model.belief": "lstm"})
    obs, starts, acts = episode_observations(policy)
    path = policy.save(tmp_path / "p.pt")
    back = BMILPolicy.load(path)
    assert back.config == policy.config and back.observation_space == policy.observation_space
    _, _, again = episode_observations(back)
    np.testing.assert_array_equal(again, acts)
    # a model.pt from before the spaces were stored: the task's own spaces
    s = torch.load(path, weights_only=False)
    del s["observation_space"], s["action_space"]
    torch.save(s, tmp_path / "old.pt")
    old = BMILPolicy.load(tmp_path / "old.pt")
    assert old.action_space == policy.action_space and old.observation_space.shape == (2,)
    np.testing.assert_array_equal(episode_observations(old)[2], acts)
    # a run folder: its model.pt
    (tmp_path / "run").mkdir()
    policy.save(tmp_path / "run" / "model.pt")
    np.testing.assert_array_equal(episode_observations(BMILPolicy.load(tmp_path / "run"))[2], acts)


# ---------------------------------------------------------------- TorchScript
@pytest.mark.parametrize("algo, belief", [("bmil", "gru"), ("bmil", "lstm"), ("bmil", "transformer"),
                                          ("gail", None)])
def test_exported_network_acts_as_predict(tmp_path, algo, belief):
    sets = {"model.belief": belief, "model.attention_window": 4} if belief else {}
    policy = make_policy(algo, **sets)
    obs, starts, acts = episode_observations(policy)
    net = torch.jit.load(str(policy.export(tmp_path / "policy.ts")))
    assert all(p.requires_grad for p in policy.model.parameters())  # the policy itself is left as it was
    leaves = []
    tree_map(leaves.append, policy.initial_state(1).belief)
    prev = torch.zeros(1, 1)
    out = []
    for o, s in zip(obs, starts):
        res = net(torch.as_tensor(o)[None], prev, *leaves, torch.tensor([float(s)]))
        a, leaves = res[0], list(res[1:])
        assert len(leaves) == {"gru": 1, "lstm": 2, "transformer": 2, None: 0}[belief]
        assert not a.requires_grad  # an inference network
        out.append(a[0].numpy())
        prev = a
    np.testing.assert_allclose(np.stack(out), acts, rtol=1e-5, atol=1e-5)
    assert len(set(np.round(acts[:, 0], 4))) > 3  # the actions vary: the test could fail


def test_export_refuses_an_observation_stack(tmp_path):
    with pytest.raises(ValueError, match="export supports belief and plain feed-forward policies, not observation stacks"):
        make_policy("gail-stack").export(tmp_path / "x.ts")


# ---------------------------------------------------------------- every belief module trains and resumes
@pytest.mark.parametrize("kind", list(BELIEFS))
def test_each_belief_module_trains_checkpoints_and_resumes(tmp_path, kind):
    cfg = make_config("bmil", TASK, 0, progress=False, eval_every=0)
    override(cfg, ["rollout.num_envs=4", "rollout.num_expert_streams=2", "rollout.replay_streams=2",
                   "rollout.num_demos=5", "rollout.tbptt_updates=2", "model.belief_dim=32",
                   "model.attention_window=4", f"model.belief={kind}"])
    tr = Trainer(cfg, tmp_path)
    for _ in range(3):
        stats = tr.update()
        assert all(np.isfinite(v) for k, v in stats.items() if k.endswith("_loss")), stats
    tr.save_checkpoint()
    again = Trainer(cfg, tmp_path)
    again.load_checkpoint(tmp_path / "checkpoint.pt")
    for name in ("expert", "replay"):
        a, b = getattr(tr, name).carry, getattr(again, name).carry
        torch.testing.assert_close(b.state, a.state, rtol=0, atol=0)
        assert len(b.hist) == len(a.hist) and b.hist.maxlen == 2
        for x, y in zip(a.hist, b.hist):
            torch.testing.assert_close(y[0], x[0], rtol=0, atol=0)
            for u, v in zip(x[1:], y[1:]):
                assert torch.equal(u, v)
    # the agent's environments restart on resume: its carry starts from a fresh state
    fresh = again.model.belief.initial_state(4)
    torch.testing.assert_close(again.collector.carry.state, fresh, rtol=0, atol=0)
    assert len(again.collector.carry.hist) == 0
    for p, q in zip(tr.model.parameters(), again.model.parameters()):
        assert torch.equal(p, q)
    assert np.isfinite(again.update()["disc_loss"])
