import gymnasium as gym
import numpy as np
import pytest

import bmil  # noqa: F401  (registers the tasks)
from bmil.envs import PartialObservation, make_env, parse_task, task_mask

EXPECTED = {  # (-P size, -V size) of the v5 suite
    "Hopper": (5, 6), "HalfCheetah": (8, 9), "Walker2d": (8, 9), "InvertedDoublePendulum": (6, 3),
    "Ant": (91, 14), "Humanoid": (247, 101), "InvertedPendulum": (2, 2),
}
# What each view keeps, written out by hand from the v5 sources (not from bmil's own tables).
HAND_MASKS = {
    "Hopper": (list(range(0, 5)), list(range(5, 11))),
    "HalfCheetah": (list(range(0, 8)), list(range(8, 17))),
    "Walker2d": (list(range(0, 8)), list(range(8, 17))),
    "InvertedDoublePendulum": ([0, 1, 2, 3, 4, 8], [5, 6, 7]),
    "Ant": (list(range(0, 13)) + list(range(27, 105)), list(range(13, 27))),
    "Humanoid": (list(range(0, 22)) + list(range(45, 175)) + list(range(253, 348)),
                 list(range(22, 45)) + list(range(175, 253))),
    "InvertedPendulum": ([0, 1], [2, 3]),
}


@pytest.mark.parametrize("name", list(EXPECTED))
@pytest.mark.parametrize("view", ["P", "V"])
def test_sizes_and_mask_against_raw_v5(name, view):
    env = gym.make(f"bmil/{name}-{view}-v5")
    raw = gym.make(f"{name}-v5")
    size = EXPECTED[name][0 if view == "P" else 1]
    assert env.observation_space.shape == (size,)
    hand = HAND_MASKS[name][0 if view == "P" else 1]
    np.testing.assert_array_equal(task_mask(f"{name}-{view}"), hand)
    rng = np.random.default_rng(1)
    obs, info = env.reset(seed=3)
    robs, _ = raw.reset(seed=3)
    for t in range(60):
        np.testing.assert_array_equal(info["full_obs"], robs)
        np.testing.assert_array_equal(obs, robs[hand])
        assert np.isfinite(obs).all()
        a = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        obs, r, term, trunc, info = env.step(a)
        robs, rr, rterm, rtrunc, _ = raw.step(a)
        assert r == rr and term == rterm and trunc == rtrunc
        if term or trunc:
            obs, info = env.reset(seed=4 + t)
            robs, _ = raw.reset(seed=4 + t)


def test_position_view_holds_qpos_and_no_velocity():
    env = gym.make("bmil/Hopper-P-v5")
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(env.action_space.sample())
    np.testing.assert_allclose(obs, env.unwrapped.data.qpos[1:], rtol=1e-6)
    envv = gym.make("bmil/Hopper-V-v5")
    obs, _ = envv.reset(seed=0)
    obs, *_ = envv.step(envv.action_space.sample())
    np.testing.assert_allclose(obs, np.clip(envv.unwrapped.data.qvel, -10, 10), rtol=1e-6)


def test_cli_names():
    assert make_env("Hopper-P").observation_space.shape == (5,)
    assert make_env("Hopper").observation_space.shape == (11,)
    spec, view = parse_task("bmil/Walker2d-V-v5")
    assert spec.name == "Walker2d" and str(view) == "V"


def test_unknown_task_lists_known_ones():
    with pytest.raises(ValueError, match=r"unknown task 'Hoppr-P'.*Hopper-P.*Humanoid-P"):
        parse_task("Hoppr-P")


def test_generic_wrapper_from_indices_and_blocks():
    base = gym.make("Pendulum-v1")  # any Box task: obs = (cos, sin, thetadot)
    env = PartialObservation(base, indices=[0, 1])
    obs, info = env.reset(seed=0)
    assert obs.shape == (2,) and np.array_equal(obs, info["full_obs"][:2])
    env2 = PartialObservation(gym.make("Ant-v5"), blocks=["qpos", "cfrc_ext"])
    assert env2.observation_space.shape == (91,)
    with pytest.raises(ValueError, match="unknown observation blocks"):
        PartialObservation(gym.make("Ant-v5"), blocks=["qpos", "velocity"])
    with pytest.raises(ValueError, match=r"distinct positions in \[0, 3\)"):
        PartialObservation(gym.make("Pendulum-v1"), indices=[0, 5])
    with pytest.raises(ValueError, match="no observation_structure"):
        PartialObservation(gym.make("Pendulum-v1"), view="P")


@pytest.mark.parametrize("name", ["Hopper", "HalfCheetah", "Walker2d", "InvertedDoublePendulum", "InvertedPendulum"])
def test_envpool_matches_gymnasium(name):
    """Same v5 dynamics and observations, from the same (noise-free) initial state."""
    ep = pytest.importorskip("envpool")
    pool = ep.make_gymnasium(f"{name}-v5", num_envs=1, seed=0, reset_noise_scale=0.0)
    ref = gym.make(f"{name}-v5", reset_noise_scale=0.0)
    o, _ = pool.reset()
    r_o, _ = ref.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        np.testing.assert_allclose(o[0], r_o, atol=1e-8)
        a = rng.uniform(-0.4, 0.4, ref.action_space.shape)
        o, r, term, trunc, _ = pool.step(a[None])
        r_o, rr, rterm, rtrunc, _ = ref.step(a)
        assert abs(r[0] - rr) < 1e-5 and bool(term[0]) == rterm
        if rterm:
            break


def test_envpool_vector_env_masks_and_resets():
    pytest.importorskip("envpool")
    from bmil.envs.vector import EnvpoolVec

    v = EnvpoolVec("Hopper-P", 3, seed=0)
    obs, _ = v.reset()
    assert obs.shape == (3, 5) and obs.dtype == np.float32
    seen_done = False
    for _ in range(200):
        obs, r, term, trunc, info = v.step(np.ones((3, 3)))
        if (term | trunc).any():
            i = int(np.flatnonzero(term | trunc)[0])
            assert info["final_obs"][i].shape == (5,)
            assert abs(obs[i][0] - 1.25) < 0.05  # the new episode starts standing (z ~ 1.25)
            seen_done = True
            break
    assert seen_done
    with pytest.raises(ValueError, match="envpool backend is not available for Ant"):
        EnvpoolVec("Ant-P", 2, seed=0)
