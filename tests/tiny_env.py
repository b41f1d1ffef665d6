"""A tiny task a user's package might register: ``gymnasium.make("tiny_env:TinyPoint-v0")``
imports this module, which registers ``TinyPoint-v0``."""

import gymnasium as gym
import numpy as np


class TinyPoint(gym.Env):
    """A point in the plane pushed by a force towards the origin; the observation names its
    blocks as Gymnasium's v5 MuJoCo tasks do."""

    observation_structure = {"pos": 2, "vel": 2}

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-1, 1, 2)
        self.v = np.zeros(2)
        return np.concatenate([self.x, self.v]), {}

    def step(self, action):
        self.v = self.v + 0.1 * np.clip(action, -1, 1)
        self.x = self.x + 0.1 * self.v
        return np.concatenate([self.x, self.v]), -float(self.x @ self.x), False, False, {}


if "TinyPoint-v0" not in gym.registry:
    gym.register("TinyPoint-v0", entry_point=TinyPoint, max_episode_steps=30)
