"""``make_steered``: the canonical EVE stack around a ManiSkill3 env and a frozen policy."""
from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

import gymnasium as gym

from eve_gym.verifiers.inputs import make_context_fn
from eve_gym.wrappers import (
    CandidateSampling,
    ChunkExecution,
    EpisodeOutcome,
    GuidedIncorporation,
    STACMonitor,
    VerifierEnsemble,
)

__all__ = ["make_steered"]

logger = logging.getLogger(__name__)


def make_steered(env: gym.Env, policy, *, verifiers: Sequence = (), task=None, num_candidates: int = 40,
                 threshold: float = 0.0, mode: str = "cumulative", triggers: Sequence[str] = ("stac",),
                 every: int = 4, gamma: float | str | None = None, action_dims: Sequence[int] | None = None,
                 weights: Mapping[str, float] | None = None, incorporation: str = "guided",
                 guidance_scale: float = 1.0, guidance_steps: int | None = None, average_weight: float = 0.5,
                 track_events: bool = True, audit=None, seed: int = 0,
                 trigger_options: Mapping[str, object] | None = None, hold: int = 0) -> gym.Env:
    """Wraps ``env`` (a batched ManiSkill3 env) and ``policy`` (a ChunkPolicy) into the EVE stack.

    Order, innermost first: EpisodeOutcome -> ChunkExecution -> CandidateSampling -> STACMonitor
    -> VerifierEnsemble -> GuidedIncorporation. With no ``verifiers`` the stack stops at the
    monitor (the unsteered arm: same candidates, same scores, nothing changed). ``task`` (a
    :class:`~eve_gym.tasks.adapters.TaskAdapter`) supplies the verifier inputs, the MS-HAB signals
    and the progress trigger; by default it is looked up from the env id. Every wrapper is usable on
    its own; each checks that what it reads is inside it. ``trigger_options`` are passed to
    :class:`~eve_gym.wrappers.STACMonitor` (``random_p``, ``first_n``, ``budget``, ``budget_quantile``,
    ``budget_score``, ``dispersion_threshold``, ``min_gap``); its random trigger is seeded from ``seed``;
    the "event" trigger asks before ``task.key_event`` holds. ``hold``: replans an answer keeps guiding,
    shifted (:class:`~eve_gym.wrappers.GuidedIncorporation`).

    Returns:
        The outermost wrapper: ``reset`` / ``step(chunk (B, H, A))`` with ``info["eve"]`` filled.
    """
    meta = policy.metadata
    if task is None:
        from eve_gym.tasks.adapters import TASKS

        task = TASKS.get(env.unwrapped.spec.id if env.unwrapped.spec else "")
    if task is None and (verifiers or track_events):
        raise ValueError("no task adapter for this env: pass `task=` (see eve_gym.tasks.adapters)")
    signals = task.signals() if (track_events and task is not None) else None
    env = EpisodeOutcome(env, subtask=task.subtask if task else None, signals=signals)
    env = ChunkExecution(env, chunk_size=meta.chunk_size, n_action_steps=meta.n_action_steps,
                         action_offset=meta.action_offset, n_obs_steps=meta.n_obs_steps)
    env = CandidateSampling(env, policy, num_candidates=num_candidates, seed=seed)
    progress_fn = task.progress if (task is not None and "progress" in triggers) else None
    event_fn = task.key_event if (task is not None and "event" in triggers) else None
    if action_dims is None and meta.gripper_index is not None:
        action_dims = [i for i in range(meta.action_dim) if i != meta.gripper_index % meta.action_dim]
    env = STACMonitor(env, threshold=threshold, n_action_steps=meta.n_action_steps, mode=mode, gamma=gamma,
                      action_dims=action_dims, triggers=triggers, every=every, progress_fn=progress_fn,
                      event_fn=event_fn, action_offset=meta.action_offset, seed=seed, **dict(trigger_options or {}))
    if not verifiers:
        return env
    context_fn = make_context_fn(policy, task)
    env = VerifierEnsemble(env, verifiers, context_fn=context_fn, weights=weights, audit=audit)
    return GuidedIncorporation(env, policy, method=incorporation, guidance_scale=guidance_scale,
                               guidance_steps=guidance_steps, average_weight=average_weight, hold=hold, seed=seed)
