"""Distribution-shift variants of the tasks, deterministic by seed.

A shift is written after the task id: ``"PickCube-v1@qpos0.2"``. Several combine with ``+``:
``"PushCube-v1@qpos0.1+anoise0.3"``. Known shifts:

| token | what changes | how |
|---|---|---|
| ``qpos<s>`` | initial joint noise (default 0.02) | env kwarg ``robot_init_qpos_noise=s`` |
| ``anoise<s>`` | Gaussian action noise, std s (normalised units) | :class:`ActionPerturbation` |
| ``delay<n>`` | actions executed n control steps late | :class:`ActionPerturbation` |

Action perturbations draw from a generator seeded by ``reset(seed=...)``, so every arm of a paired
evaluation sees the same noise sequence for the same episode.
"""
from __future__ import annotations

import re

import gymnasium as gym
import torch

__all__ = ["ActionPerturbation", "parse_shift", "apply_shift"]

_TOKEN = re.compile(r"^(qpos|anoise|delay)([0-9.]+)$")


def parse_shift(spec: str) -> dict:
    """``"qpos0.2+delay1"`` -> ``{"robot_init_qpos_noise": 0.2, "action_delay": 1}``.

    Example:
        >>> parse_shift("qpos0.1+anoise0.25")
        {'robot_init_qpos_noise': 0.1, 'action_noise': 0.25}
    """
    out: dict = {}
    for tok in filter(None, spec.split("+")):
        m = _TOKEN.match(tok)
        if not m:
            raise ValueError(f"unknown shift {tok!r}; expected qpos<std>, anoise<std> or delay<steps>")
        kind, val = m.groups()
        if kind == "qpos":
            out["robot_init_qpos_noise"] = float(val)
        elif kind == "anoise":
            out["action_noise"] = float(val)
        else:
            out["action_delay"] = int(float(val))
    return out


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


def apply_shift(env: gym.Env, shift: dict) -> gym.Env:
    """Wraps ``env`` with the wrapper-level parts of ``shift`` (kwarg parts go to ``gym.make``)."""
    if shift.get("action_noise", 0) or shift.get("action_delay", 0):
        env = ActionPerturbation(env, noise_std=shift.get("action_noise", 0.0), delay=shift.get("action_delay", 0))
    return env


def env_kwargs(shift: dict) -> dict:
    return {k: v for k, v in shift.items() if k == "robot_init_qpos_noise"}
