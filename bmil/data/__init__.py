"""Expert demonstrations: one dataset per base task holding the full observation.

The partially observed views (-P, -V) are cut from it at load time with the task's mask.
"""

from bmil.data.dataset import DatasetError, Demonstrations, load_demos, demos_path

__all__ = ["DatasetError", "Demonstrations", "load_demos", "demos_path"]
