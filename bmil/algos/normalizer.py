"""Observation normalisation shared by training and acting: running mean/std, then a clip."""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.running_mean_std import RunningMeanStd


class ObsNormalizer:
    """SB3's running mean/std over every observation the model reads (agent and expert streams),
    applied as clip((x - mean) / sqrt(var + 1e-8), -clip, clip)."""

    def __init__(self, obs_dim: int, clip: float):
        self.rms = RunningMeanStd(shape=(obs_dim,))
        self.clip = clip

    def update(self, x: np.ndarray) -> None:
        self.rms.update(x)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        c = self.clip
        return np.clip((x - self.rms.mean) / np.sqrt(self.rms.var + 1e-8), -c, c).astype(np.float32)

    def state(self) -> dict:
        return {"mean": self.rms.mean, "var": self.rms.var, "count": self.rms.count}

    def load(self, s: dict) -> None:
        self.rms.mean, self.rms.var, self.rms.count = s["mean"], s["var"], s["count"]
