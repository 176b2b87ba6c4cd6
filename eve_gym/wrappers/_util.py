"""Small helpers shared by the wrappers (tensor coercion, partial-reset indices, timing, finding a wrapper)."""
from __future__ import annotations

import gymnasium as gym
import torch

from eve_gym.vector import row_seeds

__all__ = ["as_bool", "find_wrapper", "per_row", "reset_index", "row_env", "row_generators", "row_info",
           "runs_whole_chunk", "sample_rows", "seed_rows", "set_timing"]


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


# ---------------------------------------------------------------------- many envs in one stack (B > 1)
def row_env(unwrapped, b: int):
    """``(env, index)`` that task code reads row ``b`` from: a vector of one-env CPU envs
    (:class:`~eve_gym.vector.CPUVectorEnv`) gives ``(its env b, 0)``, a batched env ``(itself, b)``."""
    row = getattr(unwrapped, "row", None)
    return row(b) if callable(row) else (unwrapped, b)


def per_row(fn, unwrapped) -> torch.Tensor:
    """``fn(env) -> (B,)`` evaluated on a batched env, or row by row on a vector of one-env envs, joined."""
    subs = getattr(unwrapped, "sub_envs", None)
    if subs is None:
        return fn(unwrapped)
    return torch.cat([torch.as_tensor(fn(s)).reshape(-1) for s in subs])


def row_info(info, b: int):
    """``info`` cut to row ``b`` (every tensor with a leading batch dimension, every per-env list)."""
    if isinstance(info, dict):
        return {k: row_info(v, b) for k, v in info.items()}
    if torch.is_tensor(info) and info.ndim >= 1:
        return info[b:b + 1]
    if isinstance(info, list):
        return info[b:b + 1]
    return info


def runs_whole_chunk(env: gym.Env) -> bool:
    """Whether rows may go on stepping while another row's episode has ended: the env holds finished
    rows (``holds_finished``, :class:`~eve_gym.vector.CPUVectorEnv`) or is a batched ManiSkill env
    (B > 1 only exists on its GPU backend, which steps every row)."""
    u = env.unwrapped
    if getattr(u, "holds_finished", False):
        return True
    return int(getattr(u, "num_envs", 1)) > 1 and type(u).__module__.startswith("mani_skill")


def row_generators(seed: int, num_envs: int, offset: int = 0) -> list[torch.Generator]:
    """One ``torch.Generator`` per env row, row ``b`` seeded ``seed + b + offset`` until its first reset."""
    return [torch.Generator().manual_seed(int(seed) + b + offset) for b in range(num_envs)]


def seed_rows(generators: list[torch.Generator], seed, idx: torch.Tensor, fn=lambda s: s) -> None:
    """Re-seeds the generators of rows ``idx`` from their episodes' seeds (``fn(seed)`` each): ``seed``
    is one int per reset row, or one int for ``idx[0]`` with ``+1`` per next row (eve_gym.vector.row_seeds)."""
    for b, s in zip(idx.tolist(), row_seeds(seed, len(idx))):
        generators[b].manual_seed(int(fn(s)))


def sample_rows(policy, hist: torch.Tensor, num_samples: int, generators: list[torch.Generator], *,
                batched: bool = False) -> torch.Tensor:
    """``policy.sample`` for the rows of ``hist``, row ``i`` drawing from ``generators[i]`` alone.

    One row: one call, exactly the single-env call. More rows: one call per row (each row's chunks
    are then bitwise those it gets alone, whatever else is in the batch), or with ``batched`` and a
    policy whose samples the initial noise determines (``policy.noise_only``), one call of all rows
    with each row's noise drawn from its own generator (the same noise; the network's batched
    arithmetic may round differently, ~1e-6).
    """
    n = hist.shape[0]
    if n == 1:
        return policy.sample(hist, num_samples, generator=generators[0])
    if batched and getattr(policy, "noise_only", False):
        m = policy.metadata
        noise = torch.cat([torch.randn((1, num_samples, m.chunk_size, m.action_dim), generator=g)
                           for g in generators])
        return policy.sample(hist, num_samples, noise=noise)
    return torch.cat([policy.sample(hist[i:i + 1], num_samples, generator=g) for i, g in enumerate(generators)])
