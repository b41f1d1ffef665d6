"""The paper's reported numbers (mean episode return after 10M paper timesteps, 5 seeds).

They are data on each suite task's spec (``TaskSpec.paper_results``, ``paper_std``); the
tables below are built from the specs for lookups by task name.
"""

from bmil.envs import TASKS, parse_task

PAPER_RESULTS = {  # task: {algo: return}
    f"{name}-{view}": dict(results) for name, spec in TASKS.items() for view, results in spec.paper_results.items()
}
PAPER_STD = {  # BMIL's +- over 5 seeds
    f"{name}-{view}": std for name, spec in TASKS.items() for view, std in spec.paper_std.items()
}


def paper_value(task: str, algo: str):
    """The paper's number for a task and method, or None (any task name; unknown ones included)."""
    try:
        spec, view = parse_task(task)
    except ValueError:
        return None
    return spec.paper_results.get(str(view), {}).get(algo) if view is not None else None
