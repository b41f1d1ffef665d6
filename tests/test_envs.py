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
    assert spec.name == "Walker2d" and view == "V"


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
