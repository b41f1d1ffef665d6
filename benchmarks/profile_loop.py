"""Where the time of the BMIL loop goes: a cProfile of N trainer iterations, grouped by phase.

    python benchmarks/profile_loop.py --task Hopper-P --iterations 150 [--env-backend envpool] [--threads 1] [--top 20]

Prints milliseconds per iteration (one iteration = 24 agent environments x 5 steps) spent in:
environment stepping, acting (the rest of the rollout), the on-policy update (belief unroll,
discriminator, A2C, L^IM, 1-step regularizers), the off-policy regularization update, and,
across both updates, the backward passes, the optimizer steps and the GRU cells; then the
functions with the most self time. cProfile adds some overhead; the shares are what matter.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

PHASES = {  # label -> (file suffix, function name) whose cumulative time is the phase
    "environment step": ("bmil/envs/vector.py", "step"),
    "rollout (acting + env)": ("bmil/algos/collector.py", "collect"),
    "off-policy update": ("bmil/algos/update.py", "replay_step"),
    "expert and replay batches": ("bmil/algos/sources.py", "next_batch"),
    "stream batches (numpy)": ("bmil/algos/streams.py", "next_batch"),
    "backward passes": ("torch/_tensor.py", "backward"),
    "optimizer steps": ("torch/optim/rmsprop.py", "step"),
    "GRU cells": ("built-in", "torch.gru_cell"),
    "linear layers": ("built-in", "torch._C._nn.linear"),
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="Hopper-P")
    p.add_argument("--algo", default="bmil")
    p.add_argument("--iterations", type=int, default=150)
    p.add_argument("--env-backend", default="gymnasium", choices=["gymnasium", "envpool"])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--top", type=int, default=20)
    a = p.parse_args()
    from throughput import demos_for

    from bmil.algos.presets import make_config, override
    from bmil.algos.trainer import Trainer

    tmp = Path(tempfile.mkdtemp())
    cfg = make_config(a.algo, a.task, 0, progress=False, eval_every=0)
    cfg.demos_path = demos_for(a.task, tmp)
    override(cfg, [f"rollout.env_backend={a.env_backend}", f"run.threads={a.threads}"])
    cfg.run.timesteps = 10**9
    tr = Trainer(cfg, tmp / "run")
    t0 = time.perf_counter()
    while tr.use_replay and len(tr.replay) < cfg.rollout.replay_streams and time.perf_counter() - t0 < 60:
        tr.update()  # warm-up: until every regularizer runs
    for _ in range(5):
        tr.update()
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    for _ in range(a.iterations):
        tr.update()
    prof.disable()
    total = (time.perf_counter() - t0) / a.iterations * 1000
    steps = cfg.rollout.num_envs * cfg.rollout.rollout_len
    print(f"{a.algo} on {a.task} ({a.env_backend}, {a.threads} thread(s)): {total:.1f} ms per iteration of {steps} "
          f"agent steps under the profiler ({steps / total * 1000:.0f} steps/s)")
    st = pstats.Stats(prof)
    found = {}
    for (file, _, name), (_, _, _, cum, _) in st.stats.items():
        for label, (suffix, fn) in PHASES.items():
            if name == fn and file.endswith(suffix) or (suffix == "built-in" and fn in name):
                found[label] = found.get(label, 0.0) + cum
    ms = {label: found.get(label, 0.0) / a.iterations * 1000 for label in PHASES}
    ms["on-policy update (the rest)"] = total - ms["rollout (acting + env)"] - ms["off-policy update"]
    for label, v in ms.items():
        print(f"  {label:28s} {v:7.2f} ms  {v / total:6.1%}")
    print()
    st.sort_stats("tottime").print_stats(a.top)


if __name__ == "__main__":
    main()
