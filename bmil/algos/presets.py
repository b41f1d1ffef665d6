"""The paper's methods as configurations of the one trainer."""

from __future__ import annotations

import dataclasses
from typing import Callable

from bmil.algos.config import TrainConfig

PRESETS: dict[str, tuple[str, Callable[[TrainConfig], None]]] = {}


def preset(name: str, doc: str):
    def deco(fn):
        PRESETS[name] = (doc, fn)
        return fn
    return deco


@preset("bmil", "BMIL: GRU belief shared by policy, critic and D; task-aware L^IM; forward/inverse/action regularizers at k={1,5}")
def _bmil(cfg: TrainConfig) -> None:
    pass


@preset("bmil-noreg", "BMIL without the belief regularizers (and so without replay)")
def _noreg(cfg):
    cfg.model.reg_terms = []
    cfg.rollout.replay_episodes = 0


@preset("task-agnostic", "belief trained only by the autoregressive loss L^AR, detached from policy, critic and D")
def _agnostic(cfg):
    cfg.loss.belief_training = "agnostic"
    cfg.model.reg_terms = ["forward"]
    cfg.model.ks = [1]


def make_config(algo: str, task: str, seed: int = 0, **run) -> TrainConfig:
    if algo not in PRESETS:
        raise ValueError(f"unknown algorithm {algo!r}; known: {', '.join(PRESETS)}")
    cfg = TrainConfig(algo=algo, task=task, seed=seed)
    PRESETS[algo][1](cfg)
    for k, v in run.items():
        if v is not None:
            setattr(cfg.run, k, v)
    return cfg


def list_presets() -> list[dict]:
    return [{"name": n, "description": d} for n, (d, _) in PRESETS.items()]


def override(cfg: TrainConfig, assignments: list[str]) -> TrainConfig:
    """Apply 'section.field=value' overrides (e.g. 'model.window=paper', 'rollout.num_envs=8')."""
    import json

    for a in assignments or []:
        if "=" not in a or "." not in a.split("=", 1)[0]:
            raise ValueError(f"override {a!r} must look like section.field=value")
        key, val = a.split("=", 1)
        sec, name = key.split(".", 1)
        obj = getattr(cfg, sec, None)
        if obj is None or not dataclasses.is_dataclass(obj) or name not in {f.name for f in dataclasses.fields(obj)}:
            raise ValueError(f"unknown config field {key!r}")
        cur = getattr(obj, name)
        try:
            parsed = json.loads(val)
        except json.JSONDecodeError:
            parsed = val
        if isinstance(cur, bool) and not isinstance(parsed, bool):
            raise ValueError(f"{key} needs true or false, got {val!r}")
        if isinstance(cur, float) and isinstance(parsed, int):
            parsed = float(parsed)
        setattr(obj, name, parsed)
    return cfg
