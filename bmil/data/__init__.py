"""Expert demonstrations: one dataset per base task holding the full observation.

The partially observed views (-P, -V) are cut from it at load time with the task's mask.
"""

from bmil.data.dataset import (DatasetError, Demonstrations, check_against_task, demos_path, load_demos, task_space,
                               validate)

__all__ = ["DatasetError", "Demonstrations", "check_against_task", "demos_path", "load_demos", "task_space", "validate"]
