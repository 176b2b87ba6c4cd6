"""eve_gym: test-time steering of frozen generative robot policies by zero-shot verifiers.

Public names are imported lazily so that ``import eve_gym`` stays cheap.
"""
from __future__ import annotations

# NOTE: before anything imports torch: the same CPU kernels on every x86 machine (eve_gym/numerics.py)
from eve_gym.numerics import pin_cpu_numerics as _pin_cpu_numerics

_pin_cpu_numerics()

from eve_gym.version import __version__  # noqa: E402 (after the numerics pin)

__all__ = ["__version__", "make", "make_steered", "nominal_chunk", "make_env", "load_policy"]


def __getattr__(name: str):
    if name == "make":  # the steered env eve-eval runs for a task and an arm (eve_gym/eval/build.py)
        from eve_gym.eval.build import make  # noqa: PLC0415  lazy public API: import eve_gym stays light
        return make
    if name == "make_steered":
        from eve_gym.stack import make_steered  # noqa: PLC0415  lazy public API: import eve_gym stays light
        return make_steered
    if name == "nominal_chunk":
        from eve_gym.wrappers import nominal_chunk  # noqa: PLC0415  lazy public API: import eve_gym stays light
        return nominal_chunk
    if name == "make_env":
        from eve_gym.envs import make_env  # noqa: PLC0415  lazy public API: import eve_gym stays light
        return make_env
    if name == "load_policy":
        from eve_gym.policies.factory import load_policy  # noqa: PLC0415  lazy public API: import eve_gym stays light
        return load_policy
    raise AttributeError(f"module 'eve_gym' has no attribute {name!r}")
