"""The ``bmil`` command line: a thin layer that fills the config dataclasses and calls the library."""

from __future__ import annotations

import argparse
import json
import re
import sys


def _print_json(obj) -> None:
    from bmil.utils.io import _default

    print(json.dumps(obj, indent=2, default=_default))


# ---------------------------------------------------------------- tasks
def cmd_tasks(args) -> None:
    from bmil.envs import TASKS, task_mask
    from bmil.data.dataset import full_obs_dim

    rows = []
    for name, spec in TASKS.items():
        rows.append({"task": name, "v2_full": spec.v2_full, "v2_partial": spec.v2_partial,
                     "v5_full": full_obs_dim(name), "P": len(task_mask(f"{name}-P")), "V": len(task_mask(f"{name}-V")),
                     "expert_target": spec.expert_target})
    if args.json:
        _print_json(rows)
    else:
        print(f"{'task':24s} {'v2 full':>7s} {'v2 P':>5s} {'v5 full':>7s} {'v5 P':>5s} {'v5 V':>5s}")
        for r in rows:
            print(f"{r['task']:24s} {r['v2_full']:7d} {r['v2_partial']:5d} {r['v5_full']:7d} {r['P']:5d} {r['V']:5d}")


# ---------------------------------------------------------------- experts
def cmd_expert_train(args) -> None:
    from bmil.experts.train import default_config, ship_expert, train_expert

    import dataclasses

    from bmil.experts.train import ExpertConfig

    kinds = {f.name: f.type for f in dataclasses.fields(ExpertConfig)}
    extra = {}
    for a in args.set:
        k, _, v = a.partition("=")
        if k not in kinds or k == "task":
            raise ValueError(f"unknown expert config field {k!r}; known: {', '.join(n for n in kinds if n != 'task')}")
        extra[k] = json.loads(v) if v[:1] in "[{" else (float(v) if "float" in str(kinds[k]) else
                                                          int(v) if str(kinds[k]) == "int" else v)
    cfg = default_config(args.task, algo=args.algo, timesteps=args.timesteps, seed=args.seed, **extra)
    out = args.out or f"runs/experts/{cfg.task}"
    result = train_expert(cfg, out, resume=args.resume)
    if args.ship:
        print(f"shipped to {ship_expert(cfg.task, out)}")
    if args.json:
        _print_json(result)


def cmd_expert_eval(args) -> None:
    from bmil.envs import parse_task
    from bmil.experts.train import default_config, evaluate_policy, load_expert, load_policy

    spec, _ = parse_task(args.task)
    if args.policy:  # a run's policy, e.g. to check a candidate before shipping it
        policy, info = load_policy(args.policy, args.algo or default_config(spec.name).algo), {}
    else:
        policy, info = load_expert(spec.name)
    res = evaluate_policy(policy, spec.env_id, args.episodes, seed=args.seed)
    res.update(task=spec.name, policy=str(args.policy or "shipped"), committed_return_mean=info.get("return_mean"))
    if args.json:
        _print_json(res)
    else:
        committed = f" (committed table: {info['return_mean']:.1f})" if info else ""
        print(f"{spec.name}: {res['return_mean']:.1f} +- {res['return_std']:.1f} over {args.episodes} episodes{committed}")


def cmd_expert_table(args) -> None:
    """The committed table of shipped experts (from their expert.json) against the paper's levels."""
    from bmil.envs import TASKS
    from bmil.experts.train import expert_dir
    from bmil.utils.io import read_json

    lines = ["| task | algo | train steps | return (20 episodes) | paper expert level | meets it | commit |",
             "|---|---|---|---|---|---|---|"]
    for name, spec in TASKS.items():
        p = expert_dir(name) / "expert.json"
        if not p.exists():
            lines.append(f"| {name} | - | - | no expert shipped yet | {spec.expert_target:.0f} | no | - |")
            continue
        e = read_json(p)
        ok = "yes" if e["return_mean"] >= spec.expert_target else "no"
        commit = str(e.get("commit", ""))
        # A hash (maybe "-dirty") is cut to 10 characters; a note (trained before the first commit) is not a hash.
        m = re.fullmatch(r"([0-9a-f]{7,40})(-dirty)?", commit)
        commit = m.group(1)[:10] + (m.group(2) or "") if m else "none (see expert.json)"
        lines.append(f"| {name} | {e['algo']} | {e['train_steps']} | {e['return_mean']:.1f} +- {e['return_std']:.1f} "
                     f"| {spec.expert_target:.0f} | {ok} | {commit} |")
    print("\n".join(lines))


def cmd_expert_ship(args) -> None:
    from bmil.experts.train import ship_expert

    print(f"shipped to {ship_expert(args.task, args.run)}")


# ---------------------------------------------------------------- demos
def cmd_demos_record(args) -> None:
    from bmil.data.dataset import load_file
    from bmil.data.record import record_demos

    path = record_demos(args.task, episodes=args.episodes, seed=args.seed, out=args.out, ship=args.ship,
                        stochastic=args.stochastic)
    if args.storage != "full":  # rewrite the recorded file in the lean storage (it loads to the same arrays)
        d = load_file(path)
        d.save(path, storage=args.storage)
        print(f"stored as {args.storage}: {path.stat().st_size / 1e6:.1f} MB, content sha256 {d.content_hash()}")


def cmd_demos_info(args) -> None:
    from bmil.data.dataset import load_demos

    d = load_demos(args.task, path=args.path, clip_actions=args.clip_actions)
    info = d.info(args.task)
    if args.json:
        _print_json(info)
    else:
        for k, v in info.items():
            print(f"{k:15s} {v}")


def cmd_demos_export(args) -> None:
    from bmil.data.dataset import load_demos
    from bmil.data.minari_io import export_minari

    ds = export_minari(load_demos(args.task, path=args.path, clip_actions=args.clip_actions), args.dataset_id)
    print(f"wrote Minari dataset {ds.spec.dataset_id} ({ds.total_episodes} episodes)")


def cmd_demos_import(args) -> None:
    from bmil.data.minari_io import import_minari

    d = import_minari(args.dataset_id, args.task, clip_actions=args.clip_actions)
    d.save(args.out)
    print(f"imported {d.num_episodes} episodes ({d.num_steps} steps) of {d.metadata['task']} -> {args.out} "
          f"(content sha256 {d.content_hash()})")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bmil", description="Belief-module imitation learning in POMDPs (UAI 2019).")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("tasks", help="list the task suite and its observation sizes")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_tasks)

    ex = sub.add_parser("expert", help="train, evaluate and ship experts (full observation)")
    exs = ex.add_subparsers(dest="expert_command", required=True)
    s = exs.add_parser("train", help="train an expert with SB3/sb3-contrib, resumably")
    s.add_argument("task")
    s.add_argument("--algo", choices=["sac", "tqc"], default=None)
    s.add_argument("--timesteps", type=int, default=None)
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--out", default=None, help="run folder (default runs/experts/TASK)")
    s.add_argument("--resume", action="store_true", help="continue from the run folder's last checkpoint")
    s.add_argument("--ship", action="store_true", help="copy the best policy into the package assets at the end")
    s.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override an ExpertConfig field, e.g. --set eval_episodes=20 --set stop_return=99999")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_expert_train)
    s = exs.add_parser("eval", help="evaluate the shipped expert (or a run's policy) on the true return")
    s.add_argument("task")
    s.add_argument("--episodes", type=int, default=20)
    s.add_argument("--seed", type=int, default=10_000,
                   help="episode i resets with seed + i (10000: the table's seeds; 0: the demonstrations', "
                        "which `bmil demos record` rolls out batched, so a chaotic task may differ slightly)")
    s.add_argument("--policy", help="a policy file instead of the shipped expert, e.g. runs/experts/TASK/best_policy.pt")
    s.add_argument("--algo", choices=["sac", "tqc"], help="the --policy's algorithm (default: the task's expert default)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_expert_eval)
    s = exs.add_parser("table", help="Markdown table of the shipped experts (docs/experts.md)")
    s.set_defaults(func=cmd_expert_table)
    s = exs.add_parser("ship", help="copy a finished run's best policy into the package assets")
    s.add_argument("task")
    s.add_argument("run", help="the run folder")
    s.set_defaults(func=cmd_expert_ship)

    de = sub.add_parser("demos", help="record, inspect, export and import demonstrations")
    des = de.add_subparsers(dest="demos_command", required=True)
    s = des.add_parser("record", help="roll the shipped expert out, seeded")
    s.add_argument("task")
    s.add_argument("--episodes", type=int, default=50)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", default=None)
    s.add_argument("--ship", action="store_true", help="write into the package assets instead of the cache")
    s.add_argument("--stochastic", action="store_true",
                   help="sample the expert's actions instead of taking its mean action")
    s.add_argument("--storage", choices=["full", "mujoco-state"], default="full",
                   help="full (default), or mujoco-state: keep the simulator state and recompute the rest on load "
                        "(lossless, for MuJoCo tasks with derived observation blocks such as Humanoid's)")
    s.set_defaults(func=cmd_demos_record)
    clip_help = "clip actions outside the task's action space instead of refusing the dataset"
    s = des.add_parser("info", help="summary of a task's dataset, with its content sha256")
    s.add_argument("task")
    s.add_argument("--path", default=None)
    s.add_argument("--clip-actions", action="store_true", help=clip_help)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_demos_info)
    s = des.add_parser("export", help="write a task's dataset as a local Minari dataset")
    s.add_argument("task")
    s.add_argument("--path", default=None)
    s.add_argument("--dataset-id", default=None)
    s.add_argument("--clip-actions", action="store_true", help=clip_help)
    s.set_defaults(func=cmd_demos_export)
    s = des.add_parser("import", help="read a local Minari dataset into a bmil dataset file")
    s.add_argument("dataset_id")
    s.add_argument("--task", default=None)
    s.add_argument("--out", required=True)
    s.add_argument("--clip-actions", action="store_true", help=clip_help)
    s.set_defaults(func=cmd_demos_import)

    from bmil.algos.cli import add_commands
    from bmil.experiments.cli import add_commands as add_experiment_commands

    add_commands(sub)
    add_experiment_commands(sub)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"bmil: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        from bmil.algos.trainer import NonFiniteError

        if not isinstance(e, NonFiniteError):
            raise
        print(f"bmil: training stopped: {e}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
