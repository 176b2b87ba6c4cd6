"""Small helpers shared by the wrappers (tensor coercion, partial-reset indices, timing, finding a wrapper)."""
from __future__ import annotations

import gymnasium as gym
import torch

__all__ = ["as_bool", "find_wrapper", "reset_index", "set_timing"]


def as_bool(x, num_envs: int) -> torch.Tensor:
    """Any flag (python bool, numpy, tensor) -> a new (B,) bool tensor (never a view of ``x``).

    NOTE: a copy, because wrappers update their flags in place (a partial reset zeroes rows), and
    that must not write through into a tensor the env returned to the caller.
    """
    t = torch.as_tensor(x)
    return t.reshape(-1).to(torch.bool).expand(num_envs).clone() if t.numel() == 1 else \
        t.reshape(num_envs).to(torch.bool, copy=True)


def reset_index(options: dict | None, num_envs: int) -> torch.Tensor:
    """Rows a reset touches: ``options["env_idx"]`` (partial reset) or all."""
    if options and options.get("env_idx") is not None:
        idx = torch.as_tensor(options["env_idx"]).reshape(-1)
        if idx.dtype == torch.bool:
            idx = idx.nonzero().reshape(-1)
        return idx.long()
    return torch.arange(num_envs)


def find_wrapper(env: gym.Env, cls: type) -> gym.Env | None:
    """The outermost wrapper of type ``cls`` in ``env``'s chain (``env`` itself included), or None.

    Example:
        >>> from eve_gym.testing import FakeChunkEnv
        >>> from eve_gym.wrappers import ChunkExecution, CandidateSampling
        >>> env = ChunkExecution(FakeChunkEnv(), chunk_size=4, n_action_steps=2)
        >>> find_wrapper(env, ChunkExecution) is env, find_wrapper(env, CandidateSampling)
        (True, None)
    """
    while env is not None:
        if isinstance(env, cls):
            return env
        env = getattr(env, "env", None)
    return None


def set_timing(info: dict, name: str, seconds: float) -> None:
    info.setdefault("eve", {}).setdefault("timing", {})[name] = float(seconds)
