"""Throughput of the training loop, as agent environment steps per second.

    python benchmarks/throughput.py --task Hopper-P --seconds 30 [--json] [--no-peer] [--no-memory]

Prints, measured in this one run:
  limit  the same 24 environments stepped with random actions, no learning
  bmil   the full BMIL loop (all regularizers, replay, discriminator; evaluation off), after warm-up
  gail   feed-forward GAIL through the same trainer
  also   any other presets given with --also (gail-rf, gail-rr, gail-stack, ...)
  peer   sb3-contrib RecurrentPPO on the same partially observed task (24 environments)
and the peak resident memory of a BMIL run on Humanoid-P whose replay holds 1,000 full-length
episodes. Tasks without shipped demonstrations use random-action demonstrations (same shapes,
same cost per step); the numbers do not depend on their quality.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np


def demos_for(task: str, tmp: Path) -> str | None:
    """The shipped/cached dataset, or a random-action stand-in of the same shapes."""
    from bmil.data.dataset import FORMAT_VERSION, Demonstrations, load_demos
    from bmil.data.record import rollout_episodes
    from bmil.envs import parse_task

    try:
        load_demos(task)
        return None
    except FileNotFoundError:
        pass
    spec, _ = parse_task(task)
    env = gym.make(spec.env_id)

    class Random:
        def __init__(self):
            self.rng = np.random.default_rng(0)

        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return self.rng.uniform(env.action_space.low, env.action_space.high, (len(obs),) + env.action_space.shape), None

    arrays = rollout_episodes(Random(), spec.env_id, 50, 0, deterministic=True)  # its own numpy noise
    d = Demonstrations(metadata={"task": spec.name, "env_id": spec.env_id, "format_version": FORMAT_VERSION,
                                 "note": "random actions, for benchmarking only"}, **arrays)
    path = tmp / f"{spec.name}-random.npz"
    d.save(path)
    return str(path)


def limit(task: str, num_envs: int, seconds: float, backend: str = "gymnasium") -> float:
    from bmil.envs.vector import make_vector_env

    envs = make_vector_env(task, num_envs, 0, backend)
    envs.reset(seed=list(range(num_envs)))
    rng = np.random.default_rng(0)
    low, high = envs.single_action_space.low, envs.single_action_space.high
    acts = rng.uniform(low, high, (256, num_envs) + low.shape).astype(np.float32)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        envs.step(acts[n % 256])
        n += 1
    return n * num_envs / (time.perf_counter() - t0)


def trainer_rate(algo: str, task: str, seconds: float, demos: str | None, warmup_episodes: int = 32,
                 sets: list[str] = ()) -> dict:
    """Agent steps/s of the trainer's iterations, after the replay streams are live."""
    from bmil.algos.presets import make_config, override
    from bmil.algos.trainer import Trainer

    cfg = make_config(algo, task, 0, progress=False, eval_every=0)
    cfg.demos_path = demos
    override(cfg, list(sets))
    cfg.run.timesteps = 10**9
    with tempfile.TemporaryDirectory() as d:
        tr = Trainer(cfg, d)
        t0 = time.perf_counter()
        # warm-up: until the replay streams are live (so every regularizer runs), or 60 s
        while tr.use_replay and len(tr.replay) < max(warmup_episodes, cfg.rollout.replay_streams) and time.perf_counter() - t0 < 60:
            tr.update()
        for _ in range(5):
            tr.update()
        s0, t0 = tr.agent_steps, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            tr.update()
        rate = (tr.agent_steps - s0) / (time.perf_counter() - t0)
        return {"steps_per_s": rate, "replay_episodes": len(tr.replay) if tr.replay is not None else 0}


def peer_rate(task: str, num_envs: int, seconds: float) -> float | None:
    try:
        from sb3_contrib import RecurrentPPO
    except ImportError:
        return None
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    from bmil.envs import env_id

    env = make_vec_env(env_id(task), n_envs=num_envs, seed=0)
    model = RecurrentPPO("MlpLstmPolicy", env, n_steps=32, batch_size=num_envs * 32 // 4, device="cpu", seed=0, verbose=0)

    class Timer(BaseCallback):
        def __init__(self):
            super().__init__()
            self.t0 = None
            self.s0 = 0

        def _on_step(self):
            if self.t0 is None and self.num_timesteps >= num_envs * 64:  # after two rollouts (warm-up)
                self.t0, self.s0 = time.perf_counter(), self.num_timesteps
            return self.t0 is None or time.perf_counter() - self.t0 < seconds

    cb = Timer()
    model.learn(10**9, callback=cb)
    return (model.num_timesteps - cb.s0) / (time.perf_counter() - cb.t0)


def memory_child(task: str, demos: str | None, iterations: int) -> None:
    """Fill the replay with 1,000 full-length episodes, run some iterations, print peak RSS (MiB)."""
    from bmil.algos.presets import make_config
    from bmil.algos.trainer import Trainer

    cfg = make_config("bmil", task, 0, progress=False, eval_every=0)
    cfg.demos_path = demos
    with tempfile.TemporaryDirectory() as d:
        tr = Trainer(cfg, d)
        rng = np.random.default_rng(0)
        T = 1000
        for _ in range(cfg.rollout.replay_episodes):
            tr.replay.add(rng.normal(size=(T + 1, tr.obs_dim)).astype(np.float32),
                          rng.normal(size=(T, tr.act_dim)).astype(np.float32))
        for _ in range(iterations):
            tr.update()
        print(json.dumps({"peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                          "replay_episodes": len(tr.replay), "replay_steps": len(tr.replay) * T}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="Hopper-P")
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--num-envs", type=int, default=24)
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-peer", action="store_true")
    p.add_argument("--no-memory", action="store_true")
    p.add_argument("--memory-task", default="Humanoid-P")
    p.add_argument("--env-backend", default="gymnasium", choices=["gymnasium", "envpool"])
    p.add_argument("--threads", type=int, default=1, help="torch threads of the trainer (run.threads)")
    p.add_argument("--device", default="cpu", help="run.device of the trainer, e.g. cuda")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="config overrides of the BMIL and GAIL runs, e.g. run.precision=bf16")
    p.add_argument("--no-gail", action="store_true")
    p.add_argument("--also", default="", metavar="PRESETS",
                   help="more presets through the same trainer, e.g. gail-rf,gail-rr,gail-stack")
    p.add_argument("--memory-child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--demos", default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    import torch

    import bmil  # noqa: F401
    from bmil.utils.io import git_commit

    torch.set_num_threads(a.threads)
    if a.memory_child:
        memory_child(a.task, a.demos, 20)
        return
    tmp = Path(tempfile.mkdtemp())
    demos = demos_for(a.task, tmp)
    res = {"task": a.task, "num_envs": a.num_envs, "seconds": a.seconds, "commit": git_commit(),
           "demos": "shipped" if demos is None else "random-action stand-in", "cpus": os.cpu_count()}
    sets = [f"rollout.env_backend={a.env_backend}", f"rollout.num_envs={a.num_envs}", f"run.threads={a.threads}",
            f"run.device={a.device}", *a.set]
    res["sets"] = a.set
    res["env_backend"], res["threads"], res["device"] = a.env_backend, a.threads, a.device
    if a.device != "cpu":
        res["device_name"] = torch.cuda.get_device_name() if a.device.startswith("cuda") else a.device
    res["limit_steps_per_s"] = limit(a.task, a.num_envs, a.seconds, a.env_backend)
    res["bmil_steps_per_s"] = trainer_rate("bmil", a.task, a.seconds, demos, sets=sets)["steps_per_s"]
    res["gail_steps_per_s"] = None if a.no_gail else trainer_rate("gail", a.task, a.seconds, demos, sets=sets)["steps_per_s"]
    res["also_steps_per_s"] = {algo: trainer_rate(algo, a.task, a.seconds, demos, sets=sets)["steps_per_s"]
                               for algo in filter(None, a.also.split(","))}
    res["peer_steps_per_s"] = None if a.no_peer else peer_rate(a.task, a.num_envs, a.seconds)
    res["peer"] = "sb3-contrib RecurrentPPO (MlpLstmPolicy, n_steps=32)"
    res["bmil_vs_limit"] = res["bmil_steps_per_s"] / res["limit_steps_per_s"]
    res["gail_vs_limit"] = res["gail_steps_per_s"] / res["limit_steps_per_s"] if res["gail_steps_per_s"] else None
    if res["peer_steps_per_s"]:
        res["bmil_vs_peer"] = res["bmil_steps_per_s"] / res["peer_steps_per_s"]
    if not a.no_memory:
        mdemos = demos_for(a.memory_task, tmp)
        cmd = [sys.executable, __file__, "--memory-child", "--task", a.memory_task] + (["--demos", mdemos] if mdemos else [])
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        res["memory"] = json.loads(out.strip().splitlines()[-1])
        res["memory"]["task"] = a.memory_task
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{a.task}, {a.num_envs} environments ({a.env_backend}), {a.threads} torch thread(s) on {a.device}, {a.seconds:.0f} s each, "
              f"commit {res['commit'][:12]}")
        print(f"  limit (random actions)  {res['limit_steps_per_s']:9.0f} steps/s")
        print(f"  BMIL (full loop)        {res['bmil_steps_per_s']:9.0f} steps/s  ({res['bmil_vs_limit']:.2f} of the limit)")
        if res["gail_steps_per_s"]:
            print(f"  GAIL (same trainer)     {res['gail_steps_per_s']:9.0f} steps/s  ({res['gail_vs_limit']:.2f} of the limit)")
        for algo, rate in res["also_steps_per_s"].items():
            print(f"  {algo + ' (same trainer)':23s} {rate:9.0f} steps/s  ({rate / res['limit_steps_per_s']:.2f} of the limit)")
        if res["peer_steps_per_s"]:
            print(f"  RecurrentPPO (sb3)      {res['peer_steps_per_s']:9.0f} steps/s")
        if "memory" in res:
            m = res["memory"]
            print(f"  peak RSS, BMIL on {m['task']} with {m['replay_episodes']} replayed episodes: {m['peak_rss_mib']:.0f} MiB")


if __name__ == "__main__":
    main()
