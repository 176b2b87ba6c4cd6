"""Task adapters for plain Gymnasium envs (outside ManiSkill): Pendulum-v1, shifted, as a BatchedEnv.

A :class:`GymTask` is the small part of :class:`~eve_gym.tasks.registry.TaskAdapter` that the eval
runner and :func:`~eve_gym.stack.make_steered` use: the horizon, a success test, the shifts, and the
verifier input (candidates and chunk bookkeeping; no images, no privileged state: the only verifier
that applies is the privileged simulator one, :class:`~eve_gym.verifiers.rollout.RolloutVerifier`).
Tasks are addressed as ``"<env id>"`` or ``"<env id>@<shift>"`` like the ManiSkill ones:

* ``mass<s>``: the pendulum's mass times a factor drawn per episode, uniform in [0.9 s, 1.1 s]
  (``mass3``: the shift of the worked example, docs/any_env.md),
  seeded by the episode seed (:class:`MassShift`);
* ``anoise<std>``: seeded Gaussian action noise, ``delay<n>``: actions delayed by n steps
  (:class:`~eve_gym.tasks.perturbation.ActionPerturbation`); joined by ``+``.

Success (Pendulum): balanced, i.e. upright and nearly still (``cos(theta) > 0.95`` and ``|theta_dot| < 1``
rad/s) over the episode's last 20 steps (1 s), reported on its last step in ``info["success"]`` (so
``success_once`` = ``success_at_end``); the return is the continuous outcome.
"""
from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from eve_gym.batched import BatchedEnv
from eve_gym.seeding import numpy_generator
from eve_gym.tasks.perturbation import ActionPerturbation
from eve_gym.tasks.registry import is_gym_task

__all__ = ["GYM_TASKS", "GymTask", "MassShift", "SuccessInfo", "get_gym_task", "is_gym_task", "make_gym_task_env",
           "parse_gym_shift"]


def _pendulum_success(u) -> bool:
    theta, theta_dot = (float(x) for x in np.asarray(u.state).ravel()[:2])
    return bool(np.cos(theta) > 0.95 and abs(theta_dot) < 1.0)


class SuccessInfo(gym.Wrapper):
    """Adds ``info["success"]``: ``success_fn(env.unwrapped)`` held for ``hold`` consecutive steps.

    With ``horizon`` set, success is reported only on the episode's last step (step ``horizon``): the
    task is "balanced over the last ``hold`` steps", so ``success_once`` equals ``success_at_end``.
    ``info["upright_steps"]`` is the current run of steps where ``success_fn`` held (plain int
    attributes, so :class:`~eve_gym.verifiers.rollout.RolloutVerifier` restores them with the env).
    """

    def __init__(self, env: gym.Env, success_fn: Callable[[Any], bool], *, hold: int = 1,
                 horizon: int | None = None) -> None:
        if hold < 1:
            raise ValueError(f"`hold` must be >= 1, got {hold}")
        super().__init__(env)
        self.success_fn, self.hold, self.horizon = success_fn, hold, horizon
        self.run = self.t = 0

    def _update(self, info: dict) -> dict:
        self.run = self.run + 1 if self.success_fn(self.env.unwrapped) else 0
        at_end = self.horizon is None or self.t >= self.horizon
        info["success"], info["upright_steps"] = at_end and self.run >= self.hold, self.run
        return info

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.run = self.t = 0
        return obs, self._update(info)

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.t += 1
        return obs, r, term, trunc, self._update(info)


class MassShift(gym.Wrapper):
    """Scales a physical attribute of the base env (``m``: Pendulum's mass) per episode.

    At every ``reset(seed=s)`` the factor is drawn uniformly in ``[0.9 scale, 1.1 scale]`` from the
    stream ``"mass-shift"`` of seed ``s`` (:mod:`eve_gym.seeding`), so every arm of a paired
    evaluation sees the same mass in the same episode. ``info["mass_scale"]`` holds the factor.

    Example:
        >>> env = MassShift(gym.make("Pendulum-v1"), scale=1.5)
        >>> _, info = env.reset(seed=3)
        >>> 1.35 <= info["mass_scale"] <= 1.65, env.unwrapped.m == info["mass_scale"]
        (True, True)
    """

    def __init__(self, env: gym.Env, *, scale: float, attribute: str = "m") -> None:
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"`scale` must be > 0, got {scale}")
        if not hasattr(env.unwrapped, attribute):
            raise ValueError(f"`attribute` {attribute!r} is not an attribute of {type(env.unwrapped).__name__}")
        super().__init__(env)
        self.scale, self.attribute = float(scale), attribute
        self.nominal = float(getattr(env.unwrapped, attribute))
        self.factor = 1.0

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.factor = float(numpy_generator(int(seed), "mass-shift").uniform(0.9, 1.1) * self.scale)
        setattr(self.env.unwrapped, self.attribute, self.nominal * self.factor)
        obs, info = self.env.reset(seed=seed, options=options)
        info["mass_scale"] = self.factor
        return obs, info


_SHIFT = re.compile(r"^(mass|anoise|delay)([0-9.]+)$")


def parse_gym_shift(spec: str) -> dict:
    """``"mass1.5+anoise0.2"`` -> ``{"mass": 1.5, "anoise": 0.2}``; '' -> {}.

    Raises:
        ValueError: an unknown or malformed shift (the message names it and the known kinds).
    """
    out: dict = {}
    for part in filter(None, spec.split("+")):
        m = _SHIFT.match(part)
        if m is None:
            raise ValueError(f"unknown gym-task shift {part!r}; known: mass<s>, anoise<std>, delay<n>")
        kind, value = m.group(1), m.group(2)
        try:
            out[kind] = int(value) if kind == "delay" else float(value)
        except ValueError:
            raise ValueError(f"shift {part!r}: {value!r} is not a number") from None
    return out


@dataclass(frozen=True)
class GymTask:
    """What the runner needs about a plain Gymnasium task (see the module docstring).

    Attributes:
        env_id: the Gymnasium id to ``gym.make``.
        instruction: a one-line description (records, audit logs).
        horizon: max_episode_steps.
        success_fn: (unwrapped env) -> bool, written to ``info["success"]``.
        mass_attribute: the base env's attribute that ``mass<s>`` scales.
    """

    env_id: str
    instruction: str
    horizon: int
    success_fn: Callable[[Any], bool] | None = None
    success_hold: int = 1
    """Consecutive steps ``success_fn`` must hold for ``info["success"]``."""
    success_at_end: bool = False
    """Success only counts on the episode's last step (the task: balanced at the end)."""
    rollout_lookahead: int = 0
    """Steps the rollout verifier continues each candidate with the policy's mean action (0: its own
    rows only). Pendulum: 10, since a step's reward is computed from the state before the step."""
    mass_attribute: str = "m"
    env_kwargs: dict = dataclasses.field(default_factory=dict)
    subtask: str = ""
    camera: str | None = None
    oracle: None = None
    goal: None = None

    def signals(self):
        return None

    def progress(self, env):
        raise ValueError(f"{self.env_id}: the 'progress' trigger needs a ManiSkill task adapter")

    def rollout_continuation(self, policy):
        """``obs (B, D) -> action (B, A)``: the policy's noise-free action (RolloutVerifier's look-ahead)."""

        meta = policy.metadata

        def act(obs):
            obs = torch.as_tensor(obs, dtype=torch.float32)
            b = obs.shape[0]
            zero = torch.zeros(b, 1, meta.chunk_size, meta.action_dim)
            return policy.sample(obs.reshape(b, 1, -1), 1, noise=zero)[:, 0, meta.action_offset]
        return act


GYM_TASKS: dict[str, GymTask] = {
    "Pendulum-v1": GymTask("Pendulum-v1", "swing the pendulum up and balance it upright", 200,
                           success_fn=_pendulum_success, success_hold=20,
                           success_at_end=True, rollout_lookahead=10),
}


def get_gym_task(name: str) -> tuple[GymTask, dict]:
    """Adapter and parsed shift of ``"<env id>[@<shift>]"``."""
    env_id, _, shift = name.partition("@")
    if env_id not in GYM_TASKS:
        raise KeyError(f"unknown gym task {env_id!r}; known: {sorted(GYM_TASKS)}")
    return GYM_TASKS[env_id], parse_gym_shift(shift)


def make_gym_task_env(name: str, *, max_episode_steps: int | None = None, **_ignored) -> tuple[GymTask, gym.Env]:
    """``(task, env)``: the shifted Gymnasium env as a :class:`~eve_gym.batched.BatchedEnv` (B = 1).

    Order, innermost first: ``gym.make`` (TimeLimit) -> MassShift -> SuccessInfo -> BatchedEnv ->
    ActionPerturbation (anoise / delay, on the batched torch actions). ManiSkill-only keyword arguments
    (``sensor_size``, ...) are ignored.

    Example:
        >>> task, env = make_gym_task_env("Pendulum-v1@mass1.5+anoise0.1", max_episode_steps=5)
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, bool(info["success"].shape == (1,)), task.horizon
        (torch.Size([1, 3]), True, 200)
    """
    task, shift = get_gym_task(name)
    env = gym.make(task.env_id, max_episode_steps=max_episode_steps or task.horizon, **task.env_kwargs)
    if "mass" in shift:
        env = MassShift(env, scale=shift["mass"], attribute=task.mass_attribute)
    if task.success_fn is not None:
        horizon = (max_episode_steps or task.horizon) if task.success_at_end else None
        env = SuccessInfo(env, task.success_fn, hold=task.success_hold, horizon=horizon)
    env = BatchedEnv(env)
    if shift.get("anoise", 0) or shift.get("delay", 0):
        env = ActionPerturbation(env, noise_std=float(shift.get("anoise", 0.0)), delay=int(shift.get("delay", 0)))
    return task, env
