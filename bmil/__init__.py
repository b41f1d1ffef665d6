"""bmil: belief-module imitation learning in partially observable environments (Gangwani et al., UAI 2019)."""

__version__ = "0.1.0"

from bmil.envs import register_all as _register_all

_register_all()


def __getattr__(name):
    # `from bmil import BMILPolicy`, as bmil/algos/policy.py documents; imported on first use (torch is slow to import)
    if name == "BMILPolicy":
        from bmil.algos.policy import BMILPolicy

        return BMILPolicy
    raise AttributeError(f"module 'bmil' has no attribute {name!r}")
