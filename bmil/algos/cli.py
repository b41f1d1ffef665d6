"""CLI commands of the trainer: train, eval, algos."""

from __future__ import annotations

import json


def cmd_train(args) -> None:
    from bmil.algos.config import agent_steps_for
    from bmil.algos.presets import make_config, override
    from bmil.algos.trainer import Trainer

    cfg = make_config(args.algo, args.task, args.seed, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                      device=args.device, threads=args.threads, progress=not args.no_progress)
    cfg.demos_path = args.demos
    override(cfg, args.set)
    if args.paper_timesteps is not None:
        cfg.run.timesteps = agent_steps_for(args.paper_timesteps, cfg)
    elif args.timesteps is not None:
        cfg.run.timesteps = args.timesteps
    out = args.out or f"runs/{cfg.algo}/{cfg.task}/seed{cfg.seed}"
    tr = Trainer(cfg, out)
    summary = tr.train(resume=args.resume)
    if summary:
        print(f"logs: {out}/metrics.csv, TensorBoard: tensorboard --logdir {out}/tb, summary: {out}/summary.json")
        try:
            from bmil.experiments.plots import plot_run

            print(f"plot: {plot_run(out)}")
        except ImportError:
            pass


def cmd_eval(args) -> None:
    from bmil.algos.trainer import evaluate_model, load_policy
    from pathlib import Path

    path = Path(args.run)
    cfg, model, rms = load_policy(path / "model.pt" if path.is_dir() else path)
    res = evaluate_model(model, cfg.task, rms, cfg.rollout.obs_clip, args.episodes,
                         deterministic=args.deterministic, seed=args.seed)
    res.update(algo=cfg.algo, task=cfg.task, seed=cfg.seed, deterministic=args.deterministic)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{cfg.algo} on {cfg.task}: {res['return_mean']:.1f} +- {res['return_std']:.1f} over {args.episodes} episodes")


def cmd_algos(args) -> None:
    from bmil.algos.presets import list_presets

    rows = list_presets()
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            print(f"{r['name']:16s} {r['description']}")


def add_commands(sub) -> None:
    s = sub.add_parser("train", help="train an imitation agent (BMIL or a baseline preset)")
    s.add_argument("--algo", default="bmil", help="preset name (see `bmil algos`)")
    s.add_argument("--task", default="Hopper-P")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--timesteps", type=int, default=None, help="agent environment steps")
    s.add_argument("--paper-timesteps", type=int, default=None,
                   help="the paper's timesteps, which counted expert streams too (10M = 7.5M agent steps)")
    s.add_argument("--out", default=None, help="run folder (default runs/ALGO/TASK/seedN)")
    s.add_argument("--resume", action="store_true")
    s.add_argument("--demos", default=None, help="dataset file (default: the shipped or cached one)")
    s.add_argument("--eval-every", type=int, default=None)
    s.add_argument("--eval-episodes", type=int, default=None)
    s.add_argument("--device", default=None)
    s.add_argument("--threads", type=int, default=None)
    s.add_argument("--no-progress", action="store_true")
    s.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override any config field, e.g. --set model.window=paper --set rollout.num_envs=8")
    s.set_defaults(func=cmd_train)
    s = sub.add_parser("eval", help="evaluate a trained run on the true task return")
    s.add_argument("run", help="run folder (or its model.pt)")
    s.add_argument("--episodes", type=int, default=10)
    s.add_argument("--seed", type=int, default=10_000)
    s.add_argument("--deterministic", action="store_true")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_eval)
    s = sub.add_parser("algos", help="list the algorithm presets")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_algos)
