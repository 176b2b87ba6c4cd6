"""Presents a plain Gymnasium env or a Gymnasium vector env as a batched torch env (ManiSkill style)."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

__all__ = ["BatchedEnv"]


def _to_torch(x):
    if isinstance(x, dict):
        return {k: _to_torch(v) for k, v in x.items()}
    if isinstance(x, (np.ndarray, np.generic, bool, int, float)):
        arr = np.asarray(x)
        if arr.dtype == object:
            return x
        return torch.as_tensor(arr.astype(np.float32) if arr.dtype == np.float64 else arr)
    return x


class BatchedEnv(gym.Env):
    """Adapter so that eve_gym's wrappers, written for ManiSkill's batched torch envs, run anywhere.

    * A plain ``gym.Env`` with a Box action space (numpy, unbatched) becomes B = 1: observations
      (1, D), rewards and flags (1,), info scalars as (1,) tensors.
    * A ``gym.vector.VectorEnv`` (B = ``num_envs``, numpy) becomes torch with the same leading B.
      Build it with ``autoreset_mode=AutoresetMode.DISABLED``: eve_gym resets finished envs itself,
      and ``reset(options={"env_idx": idx})`` is translated to Gymnasium's ``reset_mask``.

    ManiSkill's CPU backend refuses ``num_envs > 1``; a vector env of single ManiSkill envs wrapped
    in ManiSkill's ``CPUGymWrapper`` goes through this adapter too.

    Example:
        >>> env = BatchedEnv(gym.make("Pendulum-v1"))
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, env.num_envs
        (torch.Size([1, 3]), 1)
        >>> obs, r, term, trunc, info = env.step(torch.zeros(1, 1))
        >>> r.shape, term.dtype
        (torch.Size([1]), torch.bool)

    Change logs:
        v0.1.0: added.
    """

    metadata = {"render_modes": []}

    def __init__(self, env: gym.Env | gym.vector.VectorEnv) -> None:
        self.env = env
        self.vector = isinstance(env, gym.vector.VectorEnv)
        self.num_envs = env.num_envs if self.vector else 1
        single = env.single_action_space if self.vector else env.action_space
        if not isinstance(single, gym.spaces.Box):
            raise TypeError(f"BatchedEnv needs a Box action space, got {single}")
        self.single_action_space = single
        self.action_space = gym.spaces.Box(np.broadcast_to(single.low, (self.num_envs, *single.shape)),
                                           np.broadcast_to(single.high, (self.num_envs, *single.shape)),
                                           dtype=np.float32)
        obs_space = env.single_observation_space if self.vector else env.observation_space
        self.single_observation_space = obs_space
        self.observation_space = gym.vector.utils.batch_space(obs_space, self.num_envs)
        self.spec = getattr(env, "spec", None)

    @property
    def unwrapped(self):
        return self

    def _obs(self, obs):
        t = _to_torch(obs)
        return t if self.vector else (t[None] if torch.is_tensor(t) else t)

    def _flag(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x)).reshape(self.num_envs).bool()

    def _info(self, info: dict) -> dict:
        out = {}
        for k, v in info.items():
            if k.startswith("_"):
                continue
            t = _to_torch(v)
            out[k] = t.reshape(1, *t.shape) if (not self.vector and torch.is_tensor(t)) else t
        return out

    def reset(self, *, seed=None, options=None):
        options = dict(options or {})
        idx = options.pop("env_idx", None)
        if idx is not None and self.vector:
            mask = np.zeros(self.num_envs, bool)
            mask[np.asarray(torch.as_tensor(idx).reshape(-1))] = True
            options["reset_mask"] = mask
        obs, info = self.env.reset(seed=seed, options=options or None)
        return self._obs(obs), self._info(info)

    def step(self, action):
        a = torch.as_tensor(action).detach().cpu().numpy().astype(np.float32)
        a = a.reshape(self.num_envs, *self.single_action_space.shape)
        obs, r, term, trunc, info = self.env.step(a if self.vector else a[0])
        rew = torch.as_tensor(np.asarray(r, np.float32)).reshape(self.num_envs)
        return self._obs(obs), rew, self._flag(term), self._flag(trunc), self._info(info)

    def close(self):
        self.env.close()
