"""The actuation shifts (``anoise<s>``, ``delay<n>``): a wrapper on the per-step actions of any env.

It imports no simulator, so a Gymnasium task (:mod:`eve_gym.tasks.gym_tasks`) takes the same shift as a ManiSkill
one (:mod:`eve_gym.tasks.shifts` applies it there) without loading ManiSkill.
"""

from __future__ import annotations

import gymnasium as gym
import torch

__all__ = ["ActionPerturbation"]


class ActionPerturbation(gym.Wrapper):
    """Adds seeded Gaussian noise to, and/or delays, every per-step action (a shift in actuation).

    Example:
        >>> from eve_gym.testing import FakeChunkEnv
        >>> env = ActionPerturbation(FakeChunkEnv(), delay=1)
        >>> _ = env.reset(seed=0)
        >>> *_, info = env.step(torch.ones(1, 2)); info["action"].tolist()
        [[0.0, 0.0]]
    """

    def __init__(self, env: gym.Env, *, noise_std: float = 0.0, delay: int = 0) -> None:
        if noise_std < 0 or delay < 0:
            raise ValueError(f"`noise_std` and `delay` must be >= 0, got {noise_std}, {delay}")
        super().__init__(env)
        self.noise_std, self.delay = noise_std, delay
        self.generator = torch.Generator().manual_seed(0)
        self.queue: list[torch.Tensor] = []

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.generator.manual_seed(int(seed) + 104729)
        self.queue = []
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        a = torch.as_tensor(action, dtype=torch.float32)
        if self.noise_std > 0:
            a = a + self.noise_std * torch.randn(a.shape, generator=self.generator)
        if self.delay > 0:
            self.queue.append(a)
            a = self.queue.pop(0) if len(self.queue) > self.delay else torch.zeros_like(a)
        return self.env.step(a)
