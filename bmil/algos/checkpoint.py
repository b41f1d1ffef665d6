"""Checkpoints of a training run: written atomically, read back with their config checked."""

from __future__ import annotations

import pickle
from pathlib import Path

import torch

from bmil.algos.config import TrainConfig, migrate
from bmil.utils.io import atomic_write

CKPT = "checkpoint.pt"
FORMAT = 2  # 1: the single-class trainer's layout (read by migrate_checkpoint)


def migrate_checkpoint(s: dict) -> dict:
    """A checkpoint of any earlier layout in the current one (the one place that knows old files)."""
    if s.get("format") == FORMAT:
        return s
    carry = s["carry"]
    cnt = s["counters"]
    return {
        "format": FORMAT, "config": s["config"], "commit": s.get("commit"), "model": s["model"],
        "updater": {"model_opt": s["model_opt"], "disc_opt": s["disc_opt"]},
        "normalizer": s["obs_rms"],
        "collector": {"steps": cnt["agent_steps"], "episodes_done": cnt["episodes_done"],
                      "episode_returns": s["episode_returns"], "latest_returns": s.get("latest_returns")},
        "expert": {"streams": s["expert_streams"], "obs_stack": s.get("expert_obs_stack"),
                   "carry": carry["expert_carry"], "disc_carry": carry["disc_expert_carry"]},
        "replay": {"replay": s["replay"], "streams": s["replay_streams"], "carry": carry["replay_carry"]},
        "rng": s["rng"],
        "counters": {"update": cnt["update"], "elapsed": cnt["elapsed"], "bc_samples": cnt.get("bc_samples", 0)},
        "evals": s["evals"], "demos_sha256": s.get("demos_sha256"),
    }


def config_diff(saved: dict, now: dict) -> list[str]:
    """The fields a resumed run may not change: everything but run.* and the dataset's path (its
    content is compared). Of run.*, run.timesteps (the learning-rate schedule depends on it) and
    run.precision (it changes the arithmetic) may not change either."""
    saved = migrate(saved)
    diff = [f"{sec}.{k}: {saved[sec].get(k)!r} in the checkpoint, {now[sec][k]!r} now"
            for sec in ("model", "loss", "optim", "rollout") for k in now[sec] if saved[sec].get(k) != now[sec][k]]
    diff += [f"{k}: {saved.get(k)!r} in the checkpoint, {now[k]!r} now"
             for k in ("algo", "task", "seed", "demos_clip_actions") if saved.get(k, now[k]) != now[k]]
    for k, before in (("timesteps", None), ("precision", "fp32")):  # checkpoints before bf16 were fp32
        if saved["run"].get(k, before) != now["run"][k]:
            diff.append(f"run.{k}: {saved['run'].get(k, before)!r} in the checkpoint, {now['run'][k]!r} now")
    return diff


def save(path: Path, state: dict) -> None:
    state = {"format": FORMAT, **state}
    atomic_write(path, lambda p: torch.save(state, p, pickle_protocol=pickle.HIGHEST_PROTOCOL))


def load(path: Path, cfg: TrainConfig, demos_sha256: str | None) -> dict:
    """The checkpoint at ``path``, upgraded; refused (ValueError) if it is unreadable or was made
    with another configuration or another dataset."""
    try:
        # onto the CPU: random-number states must stay CPU tensors; parameters, optimizer
        # states and carried beliefs are moved to the run's device as they are loaded
        s = torch.load(path, map_location="cpu", weights_only=False)
        s = migrate_checkpoint(s)
    except Exception as e:  # noqa: BLE001 - written atomically, so this is a foreign or damaged file
        raise ValueError(f"cannot read checkpoint {path}: {type(e).__name__}: {e}") from e
    diff = config_diff(s["config"], cfg.to_dict())
    saved_hash = s.get("demos_sha256")
    if saved_hash is not None and demos_sha256 is not None and saved_hash != demos_sha256:
        diff.append(f"demonstrations: sha256 {saved_hash[:12]} in the checkpoint, {demos_sha256[:12]} now")
    if diff:
        raise ValueError(f"--resume with a different configuration than the run in {path.parent}: " + "; ".join(diff))
    return s
