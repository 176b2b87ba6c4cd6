"""The scripted pick-and-place expert of the SimplerEnv-style tasks (:mod:`eve_gym.tasks.simpler_scene`).

:func:`expert_action` is one ``pd_ee_delta_pos`` action from privileged state (the oracle's phase machine,
:func:`eve_gym.tasks.registry._pick_then`); :func:`run_expert_episode` runs it on an env. It records the
demonstrations (:func:`eve_gym.training.demos.generate_simpler_demos`) and, rolled forward on a kinematic
model, is a chunk policy (:class:`eve_gym.policies.scripted.ScriptedChunkPolicy`).
"""

from __future__ import annotations

import numpy as np
import torch

from eve_gym.tasks import simpler_scene  # noqa: F401  (registers the scenes the expert runs in)
from eve_gym.tasks.registry import _pick_then

__all__ = ["GAIN_M_PER_STEP", "expert_action", "run_expert_episode"]

GAIN_M_PER_STEP = 0.0392
"""Realised TCP motion per control step for a unit ``pd_ee_delta_pos`` command (FINDINGS: 0.392 x 0.1 m)."""


def expert_action(
    tcp: np.ndarray,
    obj: np.ndarray,
    place: np.ndarray,
    grasped: bool,
    half: float,
    clearance: float,
    *,
    gain: float = 0.4,
) -> tuple[np.ndarray, str]:
    """One ``pd_ee_delta_pos`` action (4,) of the scripted pick-and-place expert, and its phase.

    The phase machine is the oracle's (:func:`eve_gym.tasks.registry._pick_then` with release and
    clearance): above the object, down, close, carry above the place point, lower, open, retreat.
    The arm moves toward the phase's target with a proportional step (``gain`` of the remaining
    distance per step, at most the controller's 0.1 m command). Hysteresis keeps a lowering phase
    (``descend``, ``align``) going for xy errors up to 2-2.5 cm once below the approach height.
    """
    state = {
        "tcp": np.asarray(tcp, np.float64),
        "obj": np.asarray(obj, np.float64),
        "half_size": half,
        "is_grasped": bool(grasped),
    }
    place = np.asarray(place, np.float64)
    target, grip, phase = _pick_then(state, place, release=True, clearance=clearance)
    # hysteresis: once lowering (below the approach height), a 1-2.5 cm xy error keeps lowering toward
    # the point instead of climbing back (the phase machine alone flips between the two for ever)
    tcp, obj = state["tcp"], state["obj"]
    if phase == "carry" and np.linalg.norm(obj[:2] - place[:2]) < 0.025 and obj[2] < place[2] + clearance - 0.005:
        target, phase = place.copy(), "align"
    elif phase == "pre-grasp" and np.linalg.norm(tcp[:2] - obj[:2]) < 0.02 and tcp[2] < obj[2] + 2.5 * half - 0.005:
        target, phase = obj.copy(), "descend"
    a = np.zeros(4, np.float32)
    a[:3] = np.clip(gain * (target - state["tcp"]) / GAIN_M_PER_STEP, -1.0, 1.0)
    a[3] = 1.0 if grip is None else float(grip)
    return a, phase


def _privileged(u) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    tcp = u.agent.tcp.pose.p[0].cpu().numpy()
    obj = u.source.pose.p[0].cpu().numpy()
    place = u._place_point()[0].cpu().numpy()
    grasped = bool(u.agent.is_grasping(u.source)[0])
    return tcp, obj, place, grasped


def run_expert_episode(env, seed: int, horizon: int) -> dict:
    """Runs the expert on a (ManiSkill, pd_ee_delta_pos) env from ``reset(seed)``; returns outcome flags."""
    env.reset(seed=seed)
    u = env.unwrapped
    out = {"success_once": False, "success_at_end": False, "ever_grasped": False, "steps": 0}
    for t in range(horizon):
        tcp, obj, place, grasped = _privileged(u)
        a, _ = expert_action(tcp, obj, place, grasped, u.source_half, u.clearance)
        *_, term, trunc, info = env.step(torch.as_tensor(a)[None])
        out["success_once"] |= bool(info["success"][0])
        out["ever_grasped"] |= bool(info["ever_grasped"][0])
        out["steps"] = t + 1
        if bool(torch.as_tensor(term).any() or torch.as_tensor(trunc).any()):
            break
    out["success_at_end"] = bool(info["success"][0])
    return out
