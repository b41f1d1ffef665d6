"""A small, real training run: BMIL on InvertedPendulum-P from the shipped demonstrations."""

import pytest

from bmil.algos.presets import make_config
from bmil.algos.trainer import Trainer

BUDGET = 150_000  # agent steps per seed
EVERY = 25_000  # agent steps between evaluations
SEEDS = (0, 1, 2)


@pytest.mark.slow
def test_bmil_learns_inverted_pendulum_p(tmp_path):
    """BMIL (the default configuration) reaches 90% of the expert's return (deterministic policy,
    10 held-out seeded episodes) within 150k agent steps, for at least one of three seeds tried
    in turn; the first seed that gets there ends the test.

    Spread measured at commit 5554116 on the earlier dataset of the expert's mean actions (`bmil
    train --algo bmil --task InvertedPendulum-P --seed S --timesteps 100000 --eval-every 0`, final
    evaluation on 20 episodes), seeds 0-3, as the machine comes (AVX-512) and with torch on
    ATEN_CPU_CAPABILITY=default (+ MKL on SSE4.2): deterministic return 1000, 1000, 1000, 638 and
    1000, 1000, 1000, 999; stochastic 973, 1000, 962, 395 and 930, 968, 980, 619. One run in eight
    missed 900 at 100k steps, so a single seed and budget would fail on some CPUs (as on the AMD
    machine where the old one-seed test got 818.8). With 150k steps and up to three seeds, a
    failure needs every seed to miss; at one in eight per seed that is about 0.2%, and the usual
    cost is one run to its first success. Measured again at commit 10ab947 (seed 0 as the machine
    comes at 3d2f3a1 with 10ab947's recording change uncommitted, the same training code) on the dataset of the
    expert's sampled actions (the same command, final evaluation on 50 episodes): deterministic
    1000 in all eight runs; stochastic 1000, 1000, 975, 952 and 971, 1000, 978, 975.
    The untrained policy scores below 100, so passing means it learned."""
    expert, history = None, []
    for seed in SEEDS:
        cfg = make_config("bmil", "InvertedPendulum-P", seed=seed, progress=False, eval_every=0)
        cfg.run.timesteps = BUDGET
        tr = Trainer(cfg, tmp_path / f"seed{seed}")
        expert = tr.expert_return
        start = tr.evaluate(10, deterministic=True)["return_mean"]
        assert start < 0.1 * expert, start
        curve = []
        while tr.agent_steps < BUDGET:
            while tr.agent_steps < (len(curve) + 1) * EVERY:
                tr.update()
            curve.append(tr.evaluate(10, deterministic=True)["return_mean"])
            if curve[-1] >= 0.9 * expert:
                return
        history.append((seed, curve))
    pytest.fail(f"no seed reached {0.9 * expert:.0f} within {BUDGET} agent steps: {history}")
