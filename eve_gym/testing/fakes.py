"""Small, fast fakes for doctests and wrapper tests: a batched point-mass env and a scripted policy."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from eve_gym.policies.base import GuidedSampleOutput, PolicyMetadata

__all__ = ["FakeChunkEnv", "ScriptedPolicy"]


class FakeChunkEnv(gym.Env):
    """B point masses in 2-D that move by 0.1 * action per step toward a goal at the origin.

    Batched like a ManiSkill env: observations (B, 2), actions (B, 2), rewards/flags (B,) torch
    tensors. ``info["success"]`` is True within 0.05 of the goal, which terminates the episode; the
    episode is truncated after ``max_episode_steps``. Every step echoes the action it received into
    ``info["action"]`` so tests can see what was executed.
    """

    metadata = {"render_modes": []}

    def __init__(self, num_envs: int = 1, max_episode_steps: int = 50) -> None:
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (num_envs, 2), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (num_envs, 2), np.float32)
        self.pos = torch.zeros(num_envs, 2)
        self.t = torch.zeros(num_envs, dtype=torch.long)
        self._rng = np.random.default_rng(0)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        idx = torch.arange(self.num_envs) if not options or "env_idx" not in options else \
            torch.as_tensor(options["env_idx"])
        self.pos[idx] = torch.as_tensor(self._rng.uniform(0.5, 1.0, (len(idx), 2)), dtype=torch.float32)
        self.t[idx] = 0
        return self.pos.clone(), {"success": torch.zeros(self.num_envs, dtype=torch.bool)}

    def step(self, action):
        a = torch.as_tensor(action, dtype=torch.float32).reshape(self.num_envs, 2).clamp(-1, 1)
        self.pos = self.pos + 0.1 * a
        self.t += 1
        dist = self.pos.norm(dim=1)
        success = dist < 0.05
        trunc = self.t >= self.max_episode_steps
        info = {"success": success, "action": a.clone()}
        return self.pos.clone(), -dist, success, trunc & ~success, info


class ScriptedPolicy:
    """A ChunkPolicy whose chunks are a known function of its noise.

    chunk[k, h] = clip(-obs_newest, -1, 1) + ``spread`` * noise[k, h]; guided_sample moves the same
    construction a fraction ``w / (1 + w)`` of the way to the reference, so the distance to the
    reference shrinks as the scale grows and scale 0 equals ``sample`` with the same noise.

    Example:
        >>> p = ScriptedPolicy(chunk_size=4, n_action_steps=2)
        >>> p.sample(torch.zeros(3, 1, 2), 5).shape
        torch.Size([3, 5, 4, 2])
    """

    noise_only = True
    """Its samples are a function of the initial noise alone (one batched call can serve B rows)."""

    def __init__(self, chunk_size: int = 8, n_action_steps: int = 4, n_obs_steps: int = 1,
                 spread: float = 0.1, action_dim: int = 2) -> None:
        self.spread = spread
        self.metadata = PolicyMetadata(
            chunk_size=chunk_size, n_action_steps=n_action_steps, n_obs_steps=n_obs_steps,
            action_offset=n_obs_steps - 1, action_dim=action_dim, obs_dim=action_dim,
            control_mode="fake_delta_pos", env_id="Fake-v0", action_low=(-1.0,) * action_dim,
            action_high=(1.0,) * action_dim, gripper_index=None)

    def _mean(self, obs_history):
        return (-obs_history[:, -1]).clamp(-1, 1)

    def sample(self, obs_history, num_samples, *, generator=None, noise=None):
        b, m = obs_history.shape[0], self.metadata
        shape = (b, num_samples, m.chunk_size, m.action_dim)
        noise = torch.randn(shape, generator=generator) if noise is None else noise
        return self._mean(obs_history)[:, None, None, :] + self.spread * noise

    def guided_sample(self, obs_history, reference, *, guidance_scale, guidance_steps=None, mask=None,
                      generator=None, noise=None):
        b, m = obs_history.shape[0], self.metadata
        x = self.sample(obs_history, 1, generator=generator,
                        noise=None if noise is None else noise.reshape(b, 1, m.chunk_size, m.action_dim))[:, 0]
        frac = guidance_scale / (1.0 + guidance_scale)
        mk = torch.ones_like(x) if mask is None else mask.to(x.dtype)
        out = x + frac * mk * (reference - x)
        return GuidedSampleOutput(actions=out, max_abs=out.abs().amax((1, 2)))
