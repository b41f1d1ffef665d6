"""The paper's partially observed task suite on Gymnasium's v5 MuJoCo tasks.

Each task's observation is split into named sensor blocks. The blocks come from the
v5 environment's own ``observation_structure`` where it has one (InvertedDoublePendulum
does not, so its layout is written out from the v5 source). A *view* is the list of
blocks the agent may see:

* ``P`` keeps positions (and, as in the paper's appendix table, inertia, actuator and
  contact forces) and drops every velocity sensor: the paper's POMDPs.
* ``V`` keeps only the velocity sensors: the appendix's "velocity only" variants.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Blocks that are velocities; every other block counts as "position-like" (the paper
# keeps positions, inertia, actuator and external forces in its POMDP observations).
VELOCITY_BLOCKS = ("qvel", "cvel")

# InvertedDoublePendulum-v5 has no observation_structure. Its _get_obs concatenates
# qpos[:1], sin(qpos[1:]), cos(qpos[1:]), clip(qvel, -10, 10), clip(qfrc_constraint, -10, 10)[:1].
_IDP_STRUCTURE = {"cart_x": 1, "sin": 2, "cos": 2, "qvel": 3, "constraint_force": 1}

VIEWS = ("P", "V")
VIEW_DOC = {
    "P": "positions kept, velocities removed (the paper's POMDP)",
    "V": "velocities only (the paper's appendix variants)",
}


@dataclass(frozen=True)
class TaskSpec:
    """One base task of the suite."""

    name: str  # e.g. "Hopper"
    v2_full: int  # observation sizes in the paper (gym v2)
    v2_partial: int
    expert_target: float  # the paper's expert level ("Expert (approx. avg.)")
    paper: bool = True  # one of the paper's six tasks
    env_kwargs: dict = field(default_factory=dict)

    @property
    def env_id(self) -> str:
        return f"{self.name}-v5"


TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in (
        TaskSpec("Hopper", 11, 5, 3200.0),
        TaskSpec("HalfCheetah", 17, 8, 6500.0),
        TaskSpec("Walker2d", 17, 8, 4500.0),
        TaskSpec("InvertedDoublePendulum", 11, 8, 9300.0),
        TaskSpec("Ant", 111, 97, 2400.0),
        TaskSpec("Humanoid", 376, 269, 4800.0),
        # Not in the paper: a cheap task for tests and the quick start.
        TaskSpec("InvertedPendulum", 4, 2, 1000.0, paper=False),
    )
}
PAPER_TASKS = tuple(n for n, t in TASKS.items() if t.paper)


def observation_blocks(env) -> dict[str, slice]:
    """Named slices of a v5 MuJoCo observation, in observation order."""
    u = env.unwrapped
    structure = getattr(u, "observation_structure", None)
    if structure is None:
        if env.spec is not None and env.spec.id.startswith("InvertedDoublePendulum"):
            structure = _IDP_STRUCTURE
        else:
            raise ValueError(
                f"{env.spec.id if env.spec else env} has no observation_structure; "
                "pass explicit indices to PartialObservation instead"
            )
    blocks, start = {}, 0
    for name, size in structure.items():
        if name.startswith("skipped") or size == 0:
            continue
        blocks[name] = slice(start, start + size)
        start += size
    n = env.observation_space.shape[0]
    if start != n:
        raise ValueError(f"observation structure covers {start} entries but the observation has {n}")
    return blocks


def view_blocks(blocks: dict[str, slice], view: str) -> list[str]:
    if view == "P":
        return [b for b in blocks if b not in VELOCITY_BLOCKS]
    if view == "V":
        return [b for b in blocks if b in VELOCITY_BLOCKS]
    raise ValueError(f"unknown view {view!r}; known views: {', '.join(VIEWS)}")


def indices_for(blocks: dict[str, slice], names: list[str]) -> np.ndarray:
    unknown = [n for n in names if n not in blocks]
    if unknown:
        raise ValueError(f"unknown observation blocks {unknown}; this task has {list(blocks)}")
    return np.concatenate([np.arange(blocks[n].start, blocks[n].stop) for n in names]).astype(np.int64)


def parse_task(name: str) -> tuple[TaskSpec, str | None]:
    """Accept 'Hopper', 'Hopper-P', 'Hopper-P-v5', 'bmil/Hopper-P-v5' or 'Hopper-v5'.

    Returns the base task and the view ('P', 'V', or None for the full observation).
    """
    s = name.removeprefix("bmil/").removesuffix("-v5")
    base, view = s, None
    for v in VIEWS:
        if s.endswith(f"-{v}"):
            base, view = s[: -len(v) - 1], v
    if base not in TASKS:
        known = ", ".join(f"{t}-P" for t in TASKS)
        raise ValueError(f"unknown task {name!r}. Known tasks: {known} (also -V for velocities only, or the bare name for the full observation)")
    return TASKS[base], view


def env_id(name: str) -> str:
    """Gymnasium id for a CLI task name: 'Hopper-P' -> 'bmil/Hopper-P-v5', 'Hopper' -> 'Hopper-v5'."""
    spec, view = parse_task(name)
    return spec.env_id if view is None else f"bmil/{spec.name}-{view}-v5"
