"""Does a trained discriminator tell agent from expert by its actions: at the action space's bound,
or by the policy's noise?

    python tools/d_action_cue.py RUN [RUN ...] [--episodes 5] [--json]

An agent's Gaussian noise, clipped to the action space, puts some action components exactly on
the bound; a tanh-squashed expert's never get there (Hopper's: max |a| 0.9986). For each
finished run (its model.pt holds D), on the run's own task:
  expert     D's P(expert) on the demonstrations, the belief fed the expert's actions
  agent      on stochastic agent episodes, as executed
  inside     the same agent steps with every component clipped to 0.998 x the bounds (where a
             squashed expert's actions end; meant for bounds symmetric about 0, as MuJoCo's),
             belief and observation unchanged
  mean       on episodes of the agent acting with its mean action (no noise, as in demonstrations
             of an expert's mean actions)
and the agent's share of components at the bound. If "inside" is much closer to "expert" than
"agent" is, D reads the bound; if "mean" is, D reads the noise (in the action or, through the
belief, in the history of actions).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from bmil.algos.checkpoint import migrate_checkpoint
from bmil.algos.config import TrainConfig
from bmil.algos.policy import BMILPolicy, PolicyState
from bmil.experts.demos import load_or_record_demos
from bmil.envs import make_env
from bmil.utils.io import read_json


def _d_prob(model, b, on, a) -> np.ndarray:
    x = model.disc_features(b, None, on, detach_belief=True)
    return torch.sigmoid(model.disc(x, a)).cpu().numpy()


def check_has_discriminator(run: str) -> None:
    """A published run's model.pt keeps the acting networks only (`bmil publish`); its D would be
    the initial one, so such a file is refused before any episode is run."""
    path = Path(run)
    file = path / "model.pt" if path.is_dir() else path
    if file.name == "model.pt" and file.exists() and torch.load(file, map_location="cpu", weights_only=False).get("acting_only"):
        raise ValueError(f"{file} holds the acting networks only (a published run), not the trained discriminator; "
                         f"give the run's own folder (its model.pt or checkpoint.pt)")


def load(run: str) -> tuple[BMILPolicy, str]:
    """A finished run's policy, or a running one's from its checkpoint.pt (D as it is now)."""
    path = Path(run)
    ckpt = path / "checkpoint.pt" if path.is_dir() and not (path / "model.pt").exists() else path
    if ckpt.name != "checkpoint.pt":  # a finished run folder or a model.pt file
        return BMILPolicy.load(run), "model.pt"
    s = migrate_checkpoint(torch.load(ckpt, map_location="cpu", weights_only=False))
    cfg = TrainConfig.from_dict(s["config"])
    env = make_env(cfg.task)
    with tempfile.TemporaryDirectory() as d:
        torch.save({"model": s["model"], "obs_dim": env.observation_space.shape[0],
                    "act_dim": env.action_space.shape[0], "config": s["config"], "obs_rms": s["normalizer"]},
                   Path(d) / "model.pt")
        steps = s["collector"]["steps"]
        return BMILPolicy.load(Path(d) / "model.pt"), f"checkpoint at {steps} agent steps"


@torch.no_grad()
def measure(run: str, episodes: int = 5, seed: int = 20_000) -> dict:
    policy, source = load(run)
    model, task = policy.model, policy.task
    if model.disc_belief is not None or model.cfg.obs_stack > 1:
        raise SystemExit(f"{run}: only D(b, o, a) without its own belief or a stack is measured here")
    low, high = policy._low, policy._high
    inner_low, inner_high = low * 0.998, high * 0.998
    env = make_env(task)
    p_agent, p_inside, at_bound, p_mean = [], [], [], []
    policy.seed(seed)
    for deterministic in (False, True):
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            state, start, done = policy.initial_state(1), np.ones(1, np.float32), False
            while not done:
                on = torch.as_tensor(policy.normalizer(obs[None].astype(np.float32)))
                acts, state, b = policy.step(obs[None], state, start, deterministic)
                start = np.zeros(1, np.float32)
                a = torch.as_tensor(acts)
                b = torch.as_tensor(b)
                if deterministic:
                    p_mean.append(_d_prob(model, b, on, a))
                else:
                    p_agent.append(_d_prob(model, b, on, a))
                    p_inside.append(_d_prob(model, b, on, torch.clamp(a, inner_low, inner_high)))
                    at_bound.append(((a <= low) | (a >= high)).any(-1).numpy())
                obs, _, term, trunc, _ = env.step(acts[0])
                done = term or trunc
    p_expert = []
    # the demonstrations the run trained on (its demos_path), else the task's own
    cfg_file = Path(run) / "config.json" if Path(run).is_dir() else Path(run).parent / "config.json"
    demos = read_json(cfg_file)["config"].get("demos_path") if cfg_file.exists() else None
    for ep in load_or_record_demos(task, demos).view(task, n=episodes):
        o, acts = ep["obs"], ep["actions"]
        state = policy.initial_state(1)
        for t in range(len(acts)):
            on = torch.as_tensor(policy.normalizer(o[t][None].astype(np.float32)))
            _, state, b = policy.step(o[t][None], state, np.array([float(t == 0)], np.float32))
            a = torch.as_tensor(acts[t][None].astype(np.float32))
            p_expert.append(_d_prob(model, torch.as_tensor(b), on, a))
            state = PolicyState(state.belief, a, state.obs_stack)  # the belief reads the expert's action
    pa, pi_, bound = np.concatenate(p_agent), np.concatenate(p_inside), np.concatenate(at_bound)
    return {"run": run, "source": source, "task": task, "episodes": episodes, "agent_steps": int(len(pa)),
            "p_expert_on_expert": float(np.mean(np.concatenate(p_expert))),
            "p_expert_on_agent": float(pa.mean()), "p_expert_on_agent_inside": float(pi_.mean()),
            "p_expert_on_agent_mean_action": float(np.concatenate(p_mean).mean()), "mean_action_steps": len(p_mean),
            "agent_steps_with_a_component_at_bound": float(bound.mean()),
            "p_expert_on_agent_at_bound_steps": float(pa[bound].mean()) if bound.any() else None,
            "p_expert_on_same_steps_inside": float(pi_[bound].mean()) if bound.any() else None,
            "p_expert_on_agent_other_steps": float(pa[~bound].mean()) if (~bound).any() else None}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    try:
        for run in a.runs:
            check_has_discriminator(run)
    except ValueError as e:
        print(f"d_action_cue: error: {e}", file=sys.stderr)
        sys.exit(2)
    for run in a.runs:
        r = measure(run, a.episodes)
        if a.json:
            print(json.dumps(r))
            continue
        f = lambda v: "-" if v is None else f"{v:.3f}"
        print(f"{run} ({r['source']}): D's P(expert) on expert {f(r['p_expert_on_expert'])}, agent {f(r['p_expert_on_agent'])}, "
              f"agent pulled inside {f(r['p_expert_on_agent_inside'])}; steps with a component at the bound "
              f"{100 * r['agent_steps_with_a_component_at_bound']:.0f}%: {f(r['p_expert_on_agent_at_bound_steps'])} "
              f"-> {f(r['p_expert_on_same_steps_inside'])} inside; other steps {f(r['p_expert_on_agent_other_steps'])}; "
              f"agent acting with its mean action {f(r['p_expert_on_agent_mean_action'])} ({r['mean_action_steps']} steps)")


if __name__ == "__main__":
    main()
