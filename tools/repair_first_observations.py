"""Put each episode's reset observation back in row 0 of a dataset recorded before commit 6b231f6.

Recorders before then kept views of an array they overwrote in place, so row 0 of every episode
held that episode's final observation. The reset observation depends only on the episode's seed,
so it is recomputed exactly; every other array is kept bit for bit. Run it from the repository:

    python tools/repair_first_observations.py bmil/assets/demos/Hopper.npz [...]

It checks that the file has the defect (row 0 == the last row) and, as a sanity check, that one
simulator step from the repaired o_0 with the recorded a_0 lands near the recorded o_1.
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np

from bmil.data.dataset import load_file


def repair(path: str) -> None:
    d = load_file(path)
    starts = d._obs_starts()
    ends = starts + d.episode_lengths
    env = gym.make(d.metadata["env_id"])
    if not all(np.array_equal(d.observations[s], d.observations[e]) for s, e in zip(starts, ends)):
        print(f"{path}: row 0 is not the final observation in every episode; left as it is")
        return
    worst = 0.0
    for i, (s, seed) in enumerate(zip(starts, d.episode_seeds)):
        o0, _ = env.reset(seed=int(seed))
        d.observations[s] = o0.astype(np.float32)
        o1, *_ = env.step(d.actions[d._act_starts()[i]])
        worst = max(worst, float(np.abs(o1.astype(np.float32) - d.observations[s + 1]).max()))
    env.close()
    d.metadata = dict(d.metadata, repaired_first_observations="tools/repair_first_observations.py")
    d.save(path)
    print(f"{path}: {d.num_episodes} first observations restored; one step from them reaches the recorded "
          f"o_1 within {worst:.2e}; content sha256 {d.content_hash()[:12]}")


if __name__ == "__main__":
    for p in sys.argv[1:]:
        repair(p)
