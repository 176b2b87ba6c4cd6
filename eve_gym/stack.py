"""``make_steered``: the canonical EVE stack around a ManiSkill3 env and a frozen policy."""
from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

import gymnasium as gym

from eve_gym.policies.cards import guidance_scale_of
from eve_gym.tasks.registry import TASKS
from eve_gym.verifiers.base import needs_images
from eve_gym.verifiers.inputs import make_context_fn
from eve_gym.wrappers import (
    CandidateSampling,
    ChunkExecution,
    EpisodeOutcome,
    GuidedIncorporation,
    STACMonitor,
    VerifierEnsemble,
)

__all__ = ["RECOMMENDED_SCHEDULE", "make_steered"]

logger = logging.getLogger(__name__)

#: what ``make_steered`` does when no ``triggers`` are given: ask at most every other replan (the "always"
#: trigger with a one-replan refractory gap) and let each answer's unexpired half guide the replan between
#: (reference hold 1). The measured reason (docs/results.md, "When to ask"): no informed trigger measured (STAC
#: per-step and cumulative at several thresholds, STAC or progress, front-loading, the grasp event) beat a blind
#: schedule at the same number of calls, and this regular schedule with the hold beat its random-timing control
#: (PickCube-v1@qpos0.1, Pivot: 83/100 against 67/100, p = 0.0037) at about a quarter of the every-replan calls.
RECOMMENDED_SCHEDULE: dict = {"triggers": ("always",), "min_gap": 1, "hold": 1}


def make_steered(env: gym.Env, policy, *, verifiers: Sequence = (), task=None, num_candidates: int = 40,
                 threshold: float = 0.0, mode: str = "cumulative", triggers: Sequence[str] | None = None,
                 every: int = 4, gamma: float | str | None = None, action_dims: Sequence[int] | None = None,
                 weights: Mapping[str, float] | None = None, incorporation: str = "guided",
                 guidance_scale: float | None = None, guidance_steps: int | None = None, average_weight: float = 0.5,
                 track_events: bool = True, audit=None, seed: int = 0,
                 trigger_options: Mapping[str, object] | None = None, hold: int | None = None,
                 min_gap: int | None = None, hold_extend: bool = False) -> gym.Env:
    """Wraps ``env`` (a batched ManiSkill3 env) and ``policy`` (a ChunkPolicy) into the EVE stack.

    Order, innermost first: EpisodeOutcome -> ChunkExecution -> CandidateSampling -> STACMonitor
    -> VerifierEnsemble -> GuidedIncorporation. With no ``verifiers`` the stack stops at the
    monitor (the unsteered arm: same candidates, same scores, nothing changed). ``task`` (a
    :class:`~eve_gym.tasks.registry.TaskAdapter`) supplies the verifier inputs, the MS-HAB signals
    and the progress trigger; by default it is looked up from the env id. Every wrapper is usable on
    its own; each checks that what it reads is inside it. ``trigger_options`` are passed to
    :class:`~eve_gym.wrappers.STACMonitor` (``random_p``, ``first_n``, ``budget``, ``budget_quantile``,
    ``budget_score``, ``dispersion_threshold``, ``min_gap``); its random trigger is seeded from ``seed``;
    the "event" trigger asks before ``task.key_event`` holds. ``hold``: replans an answer keeps guiding,
    shifted (:class:`~eve_gym.wrappers.GuidedIncorporation`; ``hold_extend``: grown back to the full chunk
    from the nearest fresh candidate at each held replan); ``min_gap``: replans the trigger stays
    silent after it fired. ``guidance_scale`` None (the default): the policy's own, from its card or its family
    (:func:`eve_gym.policies.cards.guidance_scale_of`: 2 for diffusion, 7.5 for flow matching).

    Defaults: with ``triggers=None`` the stack follows :data:`RECOMMENDED_SCHEDULE` (ask every other
    replan, hold each answer one replan; ``hold`` and ``min_gap`` default to 1). With ``triggers``
    given, ``hold`` and ``min_gap`` default to 0, so ``triggers=("always",)`` asks at every replan
    and ``triggers=("stac",), mode="per_step"`` with the calibrated threshold is the paper's
    Algorithm 1.

    Returns:
        The outermost wrapper: ``reset`` / ``step(chunk (B, H, A))`` with ``info["eve"]`` filled.
    """
    if triggers is None:
        triggers = RECOMMENDED_SCHEDULE["triggers"]
        hold = RECOMMENDED_SCHEDULE["hold"] if hold is None else hold
        min_gap = RECOMMENDED_SCHEDULE["min_gap"] if min_gap is None else min_gap
    triggers = tuple(triggers)
    hold = 0 if hold is None else hold
    options = dict(trigger_options or {})
    if min_gap is not None:
        if options.get("min_gap", min_gap) != min_gap:
            raise ValueError(f"`min_gap` {min_gap} and trigger_options['min_gap'] {options['min_gap']} disagree")
        options["min_gap"] = min_gap
    meta = policy.metadata
    if task is None:
        task = TASKS.get(env.unwrapped.spec.id if env.unwrapped.spec else "")
    if task is None and (verifiers or track_events):
        raise ValueError("no task adapter for this env: pass `task=` (see eve_gym.tasks.registry)")
    bind = getattr(policy, "bind_env", None)
    if callable(bind):  # a remote policy builds its requests' named fields (images, prompt) from this env
        bind(env, instruction=task.instruction if task is not None else None)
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
                      event_fn=event_fn, action_offset=meta.action_offset, seed=seed, **options)
    if not verifiers:
        return env
    if guidance_scale is None:
        guidance_scale = guidance_scale_of(policy)[0]
    context_fn = make_context_fn(policy, task, images=needs_images(verifiers))  # the oracle's: no renders
    env = VerifierEnsemble(env, verifiers, context_fn=context_fn, weights=weights, audit=audit)
    return GuidedIncorporation(env, policy, method=incorporation, guidance_scale=guidance_scale,
                               guidance_steps=guidance_steps, average_weight=average_weight, hold=hold,
                               hold_extend=hold_extend, seed=seed)
