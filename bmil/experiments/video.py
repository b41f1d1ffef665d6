"""`bmil video`: render a trained agent offscreen to an mp4."""

from __future__ import annotations

import os
from pathlib import Path


def record_video(run_dir: str | Path, out: str | Path, episodes: int = 1, max_steps: int | None = None,
                 width: int = 480, height: int = 480, deterministic: bool = False, seed: int = 10_000) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import imageio.v2 as imageio

    from bmil.algos.agent import run_episodes
    from bmil.algos.trainer import load_policy
    from bmil.envs import make_env

    run_dir = Path(run_dir)
    cfg, model, rms = load_policy(run_dir / "model.pt" if run_dir.is_dir() else run_dir)
    frames, returns = [], []
    kw = {"render_mode": "rgb_array", "width": width, "height": height}
    for e in range(episodes):
        res = run_episodes(model, cfg.task, rms, cfg.rollout.obs_clip, 1, deterministic, seed + e,
                           record=lambda i, f, info, env: frames.append(env.render()), max_steps=max_steps,
                           make_kwargs=kw)
        returns.append(res["returns"][0])
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fps = make_env(cfg.task).metadata.get("render_fps", 30)
    imageio.mimwrite(out, frames, fps=fps, macro_block_size=1)
    return {"out": str(out), "frames": len(frames), "episodes": episodes, "returns": returns, "fps": fps}
