"""A small, real training run: BMIL on InvertedPendulum-P from the shipped demonstrations."""

import pytest

from bmil.algos.presets import make_config
from bmil.algos.trainer import Trainer


@pytest.mark.slow
def test_bmil_learns_inverted_pendulum_p(tmp_path):
    cfg = make_config("bmil", "InvertedPendulum-P", seed=0, progress=False, eval_every=0, eval_episodes=10)
    cfg.run.timesteps = 100_000
    summary = Trainer(cfg, tmp_path).train()
    expert = summary["expert_return"]
    # the deterministic policy (the mean action) on 10 held-out seeded episodes; the stochastic
    # policy's return is reported beside it in summary.json
    assert summary["final_return_deterministic_mean"] >= 0.9 * expert, summary
    assert summary["agent_steps"] == 100_080
