"""Task adapters for plain Gymnasium envs (outside ManiSkill): Pendulum-v1, shifted, as a BatchedEnv.

A :class:`GymTask` is the small part of :class:`~eve_gym.tasks.adapters.TaskAdapter` that the eval
runner and :func:`~eve_gym.stack.make_steered` use: the horizon, a success test, the shifts, and the
verifier input (candidates and chunk bookkeeping; no images, no privileged state: the only verifier
that applies is the privileged simulator one, :class:`~eve_gym.verifiers.rollout.RolloutVerifier`).
Tasks are addressed as ``"<env id>"`` or ``"<env id>@<shift>"`` like the ManiSkill ones:

* ``mass<s>``: the pendulum's mass times a factor drawn per episode, uniform in [0.9 s, 1.1 s],
  seeded by the episode seed (:class:`MassShift`);
* ``anoise<std>``: seeded Gaussian action noise, ``delay<n>``: actions delayed by n steps
  (:class:`~eve_gym.tasks.shifts.ActionPerturbation`); joined by ``+``.

Success (Pendulum): upright and nearly still, ``cos(theta) > 0.95`` and ``|theta_dot| < 1`` rad/s, in
``info["success"]``; ``success_at_end`` is the balancing outcome, the return the continuous one.
"""
from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from eve_gym.seeding import numpy_generator
from eve_gym.verifiers.base import VerifierInput

__all__ = ["GYM_TASKS", "GymTask", "MassShift", "SuccessInfo", "get_gym_task", "is_gym_task", "make_gym_task_env",
           "parse_gym_shift"]


def _pendulum_success(u) -> bool:
    theta, theta_dot = (float(x) for x in np.asarray(u.state).ravel()[:2])
    return bool(np.cos(theta) > 0.95 and abs(theta_dot) < 1.0)


class SuccessInfo(gym.Wrapper):
    """Adds ``info["success"]`` (bool) from ``success_fn(env.unwrapped)`` after every step."""

    def __init__(self, env: gym.Env, success_fn: Callable[[Any], bool]) -> None:
        super().__init__(env)
        self.success_fn = success_fn

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        info["success"] = self.success_fn(self.env.unwrapped)
        return obs, info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        info["success"] = self.success_fn(self.env.unwrapped)
        return obs, r, term, trunc, info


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

    def context_fn(self, policy):
        """``context_fn(env, b, info, step=None) -> VerifierInput``: the candidates and chunk bookkeeping."""
        meta = policy.metadata

        def context(env, b, info, step=None):
            chunks = info["eve"]["candidates"]["chunks"][b].detach().cpu().numpy().astype(np.float32)
            return VerifierInput(
                instruction=self.instruction, images={}, camera_params={}, tcp_pose=np.zeros(7),
                control_mode=meta.control_mode, action_low=np.asarray(meta.action_low, np.float32),
                action_high=np.asarray(meta.action_high, np.float32), candidates=chunks,
                meta={"env_idx": b, "task": self.env_id, "step": step, "chunk_size": meta.chunk_size,
                      "action_offset": meta.action_offset, "n_action_steps": meta.n_action_steps})
        return context


GYM_TASKS: dict[str, GymTask] = {
    "Pendulum-v1": GymTask("Pendulum-v1", "swing the pendulum up and balance it upright", 200,
                           success_fn=_pendulum_success),
}


def is_gym_task(name: str) -> bool:
    return name.partition("@")[0] in GYM_TASKS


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
    from eve_gym.batched import BatchedEnv
    from eve_gym.tasks.shifts import ActionPerturbation

    task, shift = get_gym_task(name)
    env = gym.make(task.env_id, max_episode_steps=max_episode_steps or task.horizon, **task.env_kwargs)
    if "mass" in shift:
        env = MassShift(env, scale=shift["mass"], attribute=task.mass_attribute)
    if task.success_fn is not None:
        env = SuccessInfo(env, task.success_fn)
    env = BatchedEnv(env)
    if shift.get("anoise", 0) or shift.get("delay", 0):
        env = ActionPerturbation(env, noise_std=float(shift.get("anoise", 0.0)), delay=int(shift.get("delay", 0)))
    return task, env
