"""bmil: belief-module imitation learning in partially observable environments (Gangwani et al., UAI 2019)."""

__version__ = "0.1.0"

from bmil.envs import register_all as _register_all

_register_all()

from bmil.algos.policy import BMILPolicy  # noqa: E402  (after the tasks are registered)

__all__ = ["BMILPolicy"]
