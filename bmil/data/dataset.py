"""The demonstration dataset format, its validation and its default locations.

A dataset is one compressed ``.npz`` file per base task:

================  ======================  =========================================
key               shape                   meaning
================  ======================  =========================================
observations      (sum(T_i + 1), full)    full v5 observation, the final one included
actions           (sum(T_i), act)         expert actions
rewards           (sum(T_i),)             true task reward
terminations      (sum(T_i),)             episode ended in a terminal state
truncations       (sum(T_i),)             episode cut by the time limit
episode_lengths   (E,)                    T_i
episode_returns   (E,)                    sum of rewards of each episode
episode_seeds     (E,)                    reset seed of each episode
metadata          ()                      JSON: task, env_id, expert return, format version, commit...
================  ======================  =========================================
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bmil.envs import parse_task, task_mask
from bmil.utils.io import ASSETS, atomic_write

FORMAT_VERSION = 1
REQUIRED = ("observations", "actions", "rewards", "terminations", "truncations", "episode_lengths",
            "episode_returns", "episode_seeds", "metadata")


class DatasetError(ValueError):
    """A dataset file that cannot be used, with the reason in the message."""


def shipped_path(task: str) -> Path:
    """Where a suite task's dataset ships inside the package (for other tasks, a file that never exists)."""
    return ASSETS / "demos" / f"{parse_task(task)[0].file_name}.npz"


def cache_dir() -> Path:
    return Path(os.environ.get("BMIL_CACHE", Path.home() / ".cache" / "bmil"))


def cache_path(task: str) -> Path:
    """Where a task's dataset is recorded by default: the local cache, one file per base task."""
    return cache_dir() / "demos" / f"{parse_task(task)[0].file_name}.npz"


def demos_path(task: str) -> Path:
    """Where a task's dataset is read from: the shipped file, else the local cache."""
    p = shipped_path(task)
    return p if p.exists() else cache_path(task)


@dataclass
class Demonstrations:
    """A loaded dataset. ``observations`` is the full observation; ``view()`` masks it."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    episode_lengths: np.ndarray
    episode_returns: np.ndarray
    episode_seeds: np.ndarray
    metadata: dict

    @property
    def num_episodes(self) -> int:
        return int(len(self.episode_lengths))

    @property
    def num_steps(self) -> int:
        return int(self.episode_lengths.sum())

    @property
    def full_obs_dim(self) -> int:
        return int(self.observations.shape[1])

    def _obs_starts(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.episode_lengths + 1)[:-1]]).astype(np.int64)

    def _act_starts(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.episode_lengths)[:-1]]).astype(np.int64)

    def episodes(self, mask: np.ndarray | None = None, n: int | None = None):
        """A list of dicts with 'obs' (T+1, d), 'actions' (T, a), 'rewards', 'terminated', 'truncated'."""
        out = []
        for i, (so, sa, T) in enumerate(zip(self._obs_starts(), self._act_starts(), self.episode_lengths)):
            if n is not None and i >= n:
                break
            obs = self.observations[so:so + T + 1]
            out.append({
                "obs": obs if mask is None else obs[:, mask],
                "actions": self.actions[sa:sa + T],
                "rewards": self.rewards[sa:sa + T],
                "terminated": bool(self.terminations[sa + T - 1]),
                "truncated": bool(self.truncations[sa + T - 1]),
                "return": float(self.episode_returns[i]),
            })
        return out

    def view(self, task: str, n: int | None = None):
        """Episodes as the agent of ``task`` (e.g. 'Hopper-P') sees them."""
        spec, _ = parse_task(task)
        if spec.name != self.metadata.get("task"):
            raise DatasetError(f"dataset is for {self.metadata.get('task')!r}, not {task!r}")
        check_obs_dim(self, task)
        return self.episodes(task_mask(task), n)

    def save(self, path: str | Path) -> None:
        arrays = {k: getattr(self, k) for k in REQUIRED if k != "metadata"}
        meta = np.array(json.dumps(self.metadata))

        def write(tmp: Path):
            with open(tmp, "wb") as f:
                np.savez_compressed(f, metadata=meta, **arrays)

        atomic_write(path, write)

    def info(self, task: str | None = None) -> dict:
        """Summary; ``obs_dim`` is the agent's view (the -P view when ``task`` names no view)."""
        task = task or self.metadata["task"]
        spec, view = parse_task(task)
        mask = task_mask(f"{spec.name}-P" if view is None and spec.suite else task)
        return {
            "task": task, "episodes": self.num_episodes, "steps": self.num_steps,
            "return_mean": float(self.episode_returns.mean()), "return_std": float(self.episode_returns.std()),
            "obs_dim": int(len(mask)) if mask is not None else self.full_obs_dim,
            "full_obs_dim": self.full_obs_dim, "act_dim": int(self.actions.shape[1]),
            "expert_return": self.metadata.get("expert_return"), "format_version": self.metadata.get("format_version"),
            "commit": self.metadata.get("commit"),
        }


def full_obs_dim(task: str) -> int:
    import gymnasium as gym

    env = gym.make(parse_task(task)[0].env_id)
    n = env.observation_space.shape[0]
    env.close()
    return n


def check_obs_dim(demos: Demonstrations, task: str) -> None:
    expected = full_obs_dim(task)
    if demos.full_obs_dim != expected:
        raise DatasetError(
            f"dataset observations have size {demos.full_obs_dim} but task {task} expects full observations "
            f"of size {expected} (its partially observed view is cut from them at load time)")


def _first_nonfinite(arr: np.ndarray, starts: np.ndarray) -> tuple[int, int]:
    bad = np.flatnonzero(~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1))[0]
    ep = int(np.searchsorted(starts, bad, side="right") - 1)
    return ep, int(bad - starts[ep])


def validate(d: Demonstrations, source: str) -> None:
    """Raise DatasetError naming the first problem found."""
    L = d.episode_lengths
    E = len(L)
    if E == 0:
        raise DatasetError(f"{source}: dataset holds no episodes")
    if (L <= 0).any():
        raise DatasetError(f"{source}: episode {int(np.argmax(L <= 0))} has length {int(L[L <= 0][0])}")
    T = int(L.sum())
    expect = {"observations": T + E, "actions": T, "rewards": T, "terminations": T, "truncations": T}
    for k, n in expect.items():
        if len(getattr(d, k)) != n:
            raise DatasetError(f"{source}: '{k}' has {len(getattr(d, k))} rows but the episode lengths "
                               f"need {n}; the file is inconsistent or truncated")
    for k in ("episode_returns", "episode_seeds"):
        if len(getattr(d, k)) != E:
            raise DatasetError(f"{source}: '{k}' has {len(getattr(d, k))} entries for {E} episodes")
    for k, starts in (("observations", d._obs_starts()), ("actions", d._act_starts()), ("rewards", d._act_starts())):
        arr = getattr(d, k)
        if not np.isfinite(arr).all():
            ep, t = _first_nonfinite(arr, starts)
            raise DatasetError(f"{source}: non-finite value (NaN or inf) in '{k}' at episode {ep}, step {t}")


def load_file(path: str | Path) -> Demonstrations:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no dataset at {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in REQUIRED if k not in z.files]
            if missing:
                raise DatasetError(f"{path}: not a bmil dataset, missing {missing}")
            arrays = {k: z[k] for k in REQUIRED}
    except DatasetError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as e:
        raise DatasetError(f"{path}: corrupt or truncated dataset file ({type(e).__name__}: {e}); "
                           f"delete it and record it again") from e
    try:
        meta = json.loads(str(arrays.pop("metadata")))
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: corrupt metadata ({e})") from e
    if meta.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path}: format version {meta.get('format_version')} is not supported "
                           f"(this bmil reads version {FORMAT_VERSION})")
    d = Demonstrations(metadata=meta, **arrays)
    validate(d, str(path))
    return d


def record_command(task: str, out: str | Path | None = None) -> str:
    """The command that records a task's dataset (from the shipped expert, or one to train first)."""
    spec, _ = parse_task(task)
    to = f" --out {out}" if out is not None else ""
    if spec.suite:
        return (f"`bmil demos record {spec.name} --episodes 50{to}` (from the shipped expert; or train your own "
                f"with `bmil expert train {spec.name} --out DIR` and add `--policy DIR`)")
    return (f"`bmil demos record {spec.name} --policy DIR --episodes 50{to}`, with DIR an expert trained by "
            f"`bmil expert train {spec.name} --out DIR` (or any SB3 .zip or trained bmil run)")


def check_dataset(d: Demonstrations, task: str, source: str | Path) -> Demonstrations:
    """A loaded dataset, checked to be of ``task``'s base task (name and observation size)."""
    spec, _ = parse_task(task)
    if d.metadata.get("task") != spec.name:
        raise DatasetError(f"{source}: dataset is for task {d.metadata.get('task')!r}, not {spec.name!r}")
    check_obs_dim(d, task)
    return d


def load_demos(task: str, path: str | Path | None = None) -> Demonstrations:
    """Load a task's demonstrations (any task form; a view is cut later by ``view``): from
    ``path``, else the shipped file, else the cache.

    Only loads: a missing dataset raises FileNotFoundError with the command that records it.
    ``bmil.experts.demos.load_or_record_demos`` records it from the shipped expert first.
    """
    spec, _ = parse_task(task)
    p = Path(path) if path is not None else demos_path(task)
    if not p.exists():
        where = f"no dataset at {p}" if path is not None else f"no demonstrations for {spec.name} at {p}"
        raise FileNotFoundError(f"{where}; record them with {record_command(task, path)}")
    return check_dataset(load_file(p), task, p)
