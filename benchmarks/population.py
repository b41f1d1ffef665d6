"""Population training against the same seeds run one after another, on the same cores.

    python benchmarks/population.py --task Hopper-P --seeds 5 --seconds 30 --json

Both sides warm up until every seed's replay streams are live (so every loss runs), then run
for ``--seconds`` each (the single-seed side: each seed for --seconds / N, one after another).
Prints {"single_steps_per_s", "population_steps_per_s", "ratio", ...}: aggregate agent
environment steps per second over all seeds. ``--profile`` adds where the population's time
goes (cProfile, by phase). ``--no-single`` measures the population alone (seeds x agent steps/s),
for many seeds on a GPU:

    python benchmarks/population.py --task Hopper-P --seeds 50 --seconds 20 --device cuda --no-single --json
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import sys
import tempfile
import time
from pathlib import Path

import torch

from bmil.algos.population import Population, population_outs
from bmil.algos.presets import make_config, override
from bmil.algos.trainer import Trainer

PHASES = {"rollouts (acting + environments)": "collect", "expert and replay batches": "next_batch",
          "vmapped losses": "_vmapped", "backward": "backward", "optimizer steps": "step"}


def config(task: str, seed: int, sets: list[str]):
    cfg = make_config("bmil", task, seed, progress=False, eval_every=0)
    override(cfg, ["rollout.env_backend=auto", *sets])
    cfg.run.timesteps = 10**9
    return cfg


def warm(step, ready, limit: float = 120.0) -> None:
    t0 = time.perf_counter()
    while not ready() and time.perf_counter() - t0 < limit:
        step()
    for _ in range(3):
        step()


def single_rate(task: str, n: int, seconds: float, sets, root: Path) -> float:
    steps, elapsed = 0, 0.0
    for k in range(n):
        tr = Trainer(config(task, k, sets), root / f"single{k}")
        warm(tr.update, lambda: tr.replay is None or tr.replay.ready())
        s0, t0 = tr.agent_steps, time.perf_counter()
        while time.perf_counter() - t0 < seconds / n:
            tr.update()
        steps += tr.agent_steps - s0
        elapsed += time.perf_counter() - t0
    return steps / elapsed


def population_rate(task: str, n: int, seconds: float, sets, root: Path, profile: bool):
    seeds = list(range(n))
    pop = Population(config(task, 0, sets), seeds, population_outs(root / "pop", seeds))
    warm(pop.update, lambda: all(m.replay is None or m.replay.ready() for m in pop.members))
    prof = cProfile.Profile() if profile else None
    s0, t0 = sum(m.agent_steps for m in pop.members), time.perf_counter()
    if prof:
        prof.enable()
    while time.perf_counter() - t0 < seconds:
        pop.update()
    if prof:
        prof.disable()
    dt = time.perf_counter() - t0
    rate = (sum(m.agent_steps for m in pop.members) - s0) / dt
    phases = None
    if prof:
        st = pstats.Stats(prof)
        found = {k: 0.0 for k in PHASES}
        for (file, _, name), (_, _, _, cum, _) in st.stats.items():
            for label, fn in PHASES.items():
                if name == fn and ("bmil" in file or "torch" in file):
                    found[label] += cum
        phases = {k: round(v / dt, 3) for k, v in found.items()}  # share of the wall time
    return rate, phases


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="Hopper-P")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--profile", action="store_true")
    p.add_argument("--no-single", action="store_true", help="skip the seeds one after another (no ratio)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    sets = [f"run.threads={a.threads}", f"run.device={a.device}", *a.set]
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        single = None if a.no_single else single_rate(a.task, a.seeds, a.seconds, sets, root)
        pop, phases = population_rate(a.task, a.seeds, a.seconds, sets, root, a.profile)
    res = {"task": a.task, "seeds": a.seeds, "seconds": a.seconds, "threads": a.threads, "device": a.device,
           "sets": a.set, "single_steps_per_s": None if single is None else round(single, 1),
           "population_steps_per_s": round(pop, 1), "ratio": None if single is None else round(pop / single, 3)}
    if phases:
        res["population_profile_share_of_wall"] = phases
    print(json.dumps(res) if a.json else json.dumps(res, indent=2))


if __name__ == "__main__":
    sys.exit(main())
