"""A task's demonstrations, recorded from its shipped expert when there are none yet.

``bmil.data.load_demos`` only loads; this layer, above both the datasets and the experts, is
what commands and the trainer call to get a task's dataset: a task with a shipped expert but no
shipped dataset has it recorded from that expert into the cache on first use.
"""

from __future__ import annotations

from pathlib import Path

from bmil.data.dataset import Demonstrations, cache_path, check_dataset, demos_path, load_demos, load_file
from bmil.data.record import SAMPLED_ACTIONS, record
from bmil.envs import parse_task
from bmil.experts.train import SHIPPED, expert_fingerprint, shipped_expert

DEMO_EPISODES = 50  # the paper's dataset size


def record_expert_demos(task: str, episodes: int = DEMO_EPISODES, seed: int = 0,
                        deterministic: bool = not SAMPLED_ACTIONS) -> Demonstrations:
    """Record ``episodes`` episodes of a task's shipped expert (see bmil.data.record.record)."""
    return record(shipped_expert(task), episodes, seed, deterministic=deterministic)


def load_or_record_demos(task: str, path: str | Path | None = None, *, min_length: int = 1,
                         clip_actions: bool = False) -> Demonstrations:
    """The demonstrations of any task name: ``load_demos(task, path)``, except that a task with a
    shipped expert and no current dataset in the cache gets its 50 seeded episodes recorded from
    that expert first. An explicit ``path`` is only loaded. ``min_length`` and ``clip_actions``:
    see ``bmil.data.dataset.check_against_task``."""
    checks = {"min_length": min_length, "clip_actions": clip_actions}
    if path is not None:
        return load_demos(task, path=path, **checks)
    spec, _ = parse_task(task)
    p = demos_path(task)
    expert = expert_fingerprint(spec.name)
    if expert is None or p != cache_path(task):  # nothing to record from, or the dataset ships
        return load_demos(task, **checks)
    why, d = None, None
    if not p.exists():
        why = f"no cached demonstrations for {spec.name}"
    else:
        d = load_file(p)
        made_by = d.metadata.get("expert_sha256")
        # a cache recorded from an earlier shipped expert (an older bmil) must not pass for this
        # one's; one recorded from the user's own policy (`demos record --policy`) is kept
        if d.metadata.get("policy", SHIPPED) == SHIPPED and made_by != expert:
            why, d = f"cached demonstrations for {spec.name} came from another expert ({made_by}, shipped: {expert})", None
        elif d.metadata.get("policy", SHIPPED) == SHIPPED and d.metadata.get("deterministic_policy") != (not SAMPLED_ACTIONS):
            # the cache holds the default kind only; another kind goes to a file of its own (--out, then --demos)
            had = {True: "mean", False: "sampled", None: "unrecorded"}[d.metadata.get("deterministic_policy")]
            want = "sampled" if SAMPLED_ACTIONS else "mean"
            why, d = (f"cached demonstrations for {spec.name} hold the expert's {had} actions, not its {want} ones "
                      f"(for a dataset of another kind record it with --out FILE and train with --demos FILE)"), None
    if why is not None:
        print(f"{why}: regenerating them from the shipped expert into {p}")
        d = record_expert_demos(spec.name, DEMO_EPISODES, seed=0)
        d.save(p)
    return check_dataset(d, task, p, **checks)
