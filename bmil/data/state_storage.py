"""The ``mujoco-state`` storage: a lossless dataset file that keeps the simulator state and recomputes the rest.

A Gymnasium v5 MuJoCo observation starts with the state (``qpos`` without the skipped root
coordinates, then ``qvel``) and may go on with quantities the simulator derives from it:
Humanoid's ``cinert``, ``cvel``, ``qfrc_actuator`` and ``cfrc_ext`` are 303 of its 348 floats
and most of its file. This storage keeps the state columns as they are and, for the derived
columns, only the difference in units in the last place (ulp) between the recorded value and
the value recomputed by re-simulating the step from the previous row's state and the recorded
action. Decoding recomputes and adds the difference back, so it gives the recorded float32
observations bit for bit wherever MuJoCo computes as on the recording machine, and within the
few ulps MuJoCo itself differs by elsewhere (the stored content hash tells which).

The recomputation assumes the skipped root coordinates (the x, y position of a locomotion
task) do not change the observation, which holds for a flat floor: a violation only makes the
differences, and so the file, larger; it never makes decoding inexact.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np

STORAGE = "mujoco-state"


def state_layout(env: gym.Env) -> tuple[int, int]:
    """(skipped root coordinates, state columns) of a v5 MuJoCo task whose observation starts with its state."""
    u = env.unwrapped
    structure = getattr(u, "observation_structure", None) or {}
    model = getattr(u, "model", None)
    names = [k for k, n in structure.items() if n and k != "skipped_qpos"]
    skipped = int(structure.get("skipped_qpos", 0))
    if model is None or names[:2] != ["qpos", "qvel"]:
        raise ValueError(f"{env.spec.id if env.spec else env}: the {STORAGE} storage needs a MuJoCo task whose "
                         f"observation starts with qpos and qvel (its observation_structure: {structure or 'none'})")
    if structure["qpos"] != model.nq - skipped or structure["qvel"] != model.nv:
        raise ValueError(f"{env.spec.id}: observation_structure {structure} does not match nq={model.nq}, nv={model.nv}")
    return skipped, structure["qpos"] + structure["qvel"]


def recompute(env_id: str, observations: np.ndarray, actions: np.ndarray,
              episode_lengths: np.ndarray) -> tuple[np.ndarray, int]:
    """The derived observation columns recomputed from each previous row's state and action (zeros at episode
    starts, which have no previous row), and the number of state columns."""
    env = gym.make(env_id)
    try:
        skipped, s = state_layout(env)
        u = env.unwrapped
        nq = u.model.nq
        out = np.zeros((len(observations), observations.shape[1] - s), np.float32)
        if out.shape[1] == 0:
            return out, s
        qpos = np.zeros(nq)
        so = sa = 0
        for T in episode_lengths:
            # reset MjData per episode, as in the recording (the contact solver warm-starts from the last step);
            # set_state then replaces the reset's random state, so the seed does not matter
            env.reset(seed=0)
            for t in range(1, int(T) + 1):
                prev = observations[so + t - 1].astype(np.float64)
                qpos[skipped:] = prev[:nq - skipped]
                u.set_state(qpos, prev[nq - skipped:s])
                u.do_simulation(actions[sa + t - 1], u.frame_skip)
                out[so + t] = u._get_obs()[s:]
            so += int(T) + 1
            sa += int(T)
        return out, s
    finally:
        env.close()


def _ordered(x: np.ndarray) -> np.ndarray:
    """float32 bit patterns as int64 in the order of the floats (one step = one ulp; -0.0 and +0.0 distinct)."""
    i = np.ascontiguousarray(x, np.float32).view(np.int32).astype(np.int64)
    return np.where(i < 0, -(i & 0x7FFFFFFF) - 1, i)


def _from_ordered(o: np.ndarray) -> np.ndarray:
    bits = np.where(o < 0, (-o - 1) | 0x80000000, o).astype(np.uint32)
    return bits.view(np.float32)


def shuffle_bytes(a: np.ndarray) -> np.ndarray:
    """A 2-D array as byte planes, column by column, (itemsize, cols, rows) uint8: deflate then finds the
    slowly changing high bytes of each column next to each other (Humanoid: 7.4 -> 6.9 MB for the state)."""
    a = np.ascontiguousarray(a)
    return np.ascontiguousarray(a.view(np.uint8).reshape(a.shape[0], a.shape[1], a.itemsize).transpose(2, 1, 0))


def unshuffle_bytes(planes: np.ndarray, dtype) -> np.ndarray:
    w, d, n = planes.shape
    return np.ascontiguousarray(planes.transpose(2, 1, 0)).view(dtype).reshape(n, d)


def _zigzag(x: np.ndarray) -> np.ndarray:
    """Small signed integers as small unsigned ones (0, -1, 1, -2 -> 0, 1, 2, 3): their high bytes are zero."""
    x = x.astype(np.int64)
    return ((x << 1) ^ (x >> 63)).astype(np.uint32)


def _unzigzag(z: np.ndarray) -> np.ndarray:
    z = z.astype(np.int64)
    return (z >> 1) ^ -(z & 1)


def encode(observations: np.ndarray, actions: np.ndarray, episode_lengths: np.ndarray,
           env_id: str) -> tuple[dict, dict]:
    """Arrays that replace ``observations`` in the file, and what the metadata records about them."""
    comp, s = recompute(env_id, observations, actions, episode_lengths)
    rec = np.ascontiguousarray(observations[:, s:], np.float32)
    diff = _ordered(rec) - _ordered(comp)
    # A value whose recomputation lands far away (a contact that appears one step later, a sign flip) would
    # need 64-bit differences everywhere: such entries are kept as they are, in a short list.
    wide = np.abs(diff) >= 2**31  # zigzag needs 32 bits for |d| < 2^31
    diff[wide] = 0
    inner = np.ones(len(observations), bool)
    inner[np.concatenate([[0], np.cumsum(episode_lengths + 1)[:-1]]).astype(np.int64)] = False
    ulps = np.abs(diff[inner]).astype(np.float64)
    info = {"state_columns": s, "mujoco": mujoco.__version__,
            "exact_recomputed_fraction": float((ulps == 0).mean()) if ulps.size else 1.0,
            "residual_ulp_p99": float(np.quantile(ulps, 0.99)) if ulps.size else 0.0,
            "kept_as_recorded": int(wide.sum())}
    arrays = {"obs_state": shuffle_bytes(observations[:, :s].astype(np.float32)),
              "obs_residual": shuffle_bytes(_zigzag(diff)),
              "obs_kept_index": np.flatnonzero(wide).astype(np.int64), "obs_kept_value": rec[wide]}
    return arrays, info


def decode(arrays: dict, actions: np.ndarray, episode_lengths: np.ndarray, env_id: str) -> np.ndarray:
    """The full float32 observations from the stored state and ulp differences."""
    state = unshuffle_bytes(arrays["obs_state"], np.float32)
    diff = _unzigzag(unshuffle_bytes(arrays["obs_residual"], np.uint32))
    obs = np.zeros((len(state), state.shape[1] + diff.shape[1]), np.float32)
    obs[:, :state.shape[1]] = state
    comp, s = recompute(env_id, obs, actions, episode_lengths)
    if s != state.shape[1]:
        raise ValueError(f"{env_id} has {s} state columns here but the file stores {state.shape[1]}")
    derived = _from_ordered(_ordered(comp) + diff)
    derived.reshape(-1)[arrays["obs_kept_index"]] = arrays["obs_kept_value"]
    obs[:, s:] = derived
    return obs
