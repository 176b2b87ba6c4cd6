"""Fit the Panda's controller gains (``EE_DELTA_POS_GAIN``, ``JOINT_DELTA_POS_GAIN``) on a real env.

The gains are the realised fraction of a delta command per control step, used by
:mod:`eve_gym.ops.ee_control` and :mod:`eve_gym.robots.panda`. Each fit builds a ManiSkill3 CPU env,
runs smooth random commands and solves a least-squares problem; ``benchmarks/calibrate_controller_gain.py``
prints both fits.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import mani_skill.envs  # noqa: F401  (registers the tasks)
import numpy as np

from eve_gym.ops.ee_control import integrate_ee_delta_pos
from eve_gym.ops.rotations import rotate, rotate_inv
from eve_gym.robots.panda import PandaKinematics

__all__ = ["calibrate_ee_gain", "calibrate_joint_gain"]


def _make_env(env_id: str, control_mode: str):
    return gym.make(
        env_id,
        obs_mode="state",
        control_mode=control_mode,
        sim_backend="cpu",
        render_backend="cpu",
    )


def _segments(rng: np.random.Generator, steps: int) -> list[int]:
    """Random segment lengths (4-10 control steps) that sum to ``steps``."""
    out: list[int] = []
    while sum(out) < steps:
        out.append(int(rng.integers(4, 11)))
    out[-1] -= sum(out) - steps
    return [n for n in out if n > 0]


def _window_errors(
    paths_real: list[np.ndarray], paths_pred: Callable[[int, int], np.ndarray], window: int
) -> np.ndarray:
    errs = []
    for ep, real in enumerate(paths_real):
        for s in range(0, len(real) - window):
            errs.append(np.linalg.norm(paths_pred(ep, s) - real[s + window]))
    return np.asarray(errs)


def _least_squares_gain(cmds: list[np.ndarray], deltas: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, float]:
    """All commanded steps ``c``, realised steps ``d`` and ``gain = sum(c . d) / sum(c . c)``."""
    c, d = np.concatenate(cmds), np.concatenate(deltas)
    return c, d, float((c * d).sum() / (c * c).sum())


def _fit_report(c: np.ndarray, d: np.ndarray, gain: float, errs: np.ndarray, env_id: str,
                control_mode: str) -> dict[str, Any]:
    return {
        "gain": gain,
        "cosine": float((c * d).sum() / np.linalg.norm(c) / np.linalg.norm(d)),
        "median_error_m": float(np.median(errs)),
        "max_error_m": float(errs.max()),
        "num_steps": int(len(c)),
        "env_id": env_id,
        "control_mode": control_mode,
    }


def calibrate_ee_gain(
    env_id: str = "PickCube-v1",
    control_mode: str = "pd_ee_delta_pos",
    *,
    num_episodes: int = 3,
    steps: int = 30,
    seed: int = 0,
    window: int = 8,
) -> dict[str, Any]:
    """Fit the end-effector delta gain by least squares on random commands in a real env.

    Procedure (CPU sim, one env, state obs):

    1. For each episode ``i``: reset with ``seed + i``; split ``steps`` into random segments of
       4-10 control steps. At each segment start pick a knot command pointing from the current
       TCP towards a random point in a box around the start TCP (±10 cm in x and y, -10/+12 cm
       in z, never below 6 cm: no table contact) with a random magnitude in [0.1, 0.6] (less if
       a 0.4 gain would overshoot), and ramp the command linearly from the previous knot to it
       over the segment. Smooth commands of that size mimic what policies emit (motion-planned
       PickCube demos stay within 0.4); i.i.d. uniform commands would mostly measure the arm's
       lag instead (fit ~0.19, cosine ~0.7).
    2. Record every commanded step ``c = scale * R_base @ a[:3]`` and realised TCP step ``d``.
    3. ``gain = sum(c . d) / sum(c . c)`` (least squares through the origin over all steps).
    4. Score: for every window of ``window`` steps, integrate with the gain from the real TCP at
       the window start and compare with the real TCP at its end.

    Args:
        env_id: a ManiSkill3 task with a Panda (``agent.tcp``).
        control_mode: ``"pd_ee_delta_pos"`` or ``"pd_ee_delta_pose"``.
        num_episodes: episodes to roll out.
        steps: control steps per episode.
        seed: first reset seed; the command stream uses ``numpy.random.default_rng(seed)``.
        window: chunk length for the endpoint score.

    Returns:
        dict with ``gain`` (float), ``cosine`` (of all ``c`` and ``d``), ``median_error_m`` and
        ``max_error_m`` (window endpoints), ``num_steps``, ``env_id``, ``control_mode``.

    Example:
        >>> result = calibrate_ee_gain(num_episodes=1, steps=16)  # one real CPU env, ~1 s
        >>> 0.3 < result["gain"] < 0.5, result["median_error_m"] < 0.02
        (True, True)
    """
    if control_mode not in ("pd_ee_delta_pos", "pd_ee_delta_pose"):
        raise ValueError(
            f"`control_mode` must be 'pd_ee_delta_pos' or 'pd_ee_delta_pose', got {control_mode!r}"
        )
    if num_episodes < 1 or steps <= window:
        raise ValueError(f"need `num_episodes` >= 1 and `steps` > `window`, got {num_episodes}, {steps}")
    scale = 0.1
    rng = np.random.default_rng(seed)
    env = _make_env(env_id, control_mode)
    try:
        adim = env.action_space.shape[-1]
        cmds, deltas, paths, acts_all, quats = [], [], [], [], []
        for ep in range(num_episodes):
            env.reset(seed=seed + ep)
            agent = env.unwrapped.agent
            quat = agent.robot.pose.raw_pose[0, 3:7].cpu().numpy().astype(np.float64)
            start = agent.tcp.pose.p[0].cpu().numpy().astype(np.float64)
            low = start + [-0.1, -0.1, -0.1]
            low[2] = max(low[2], 0.06)
            high = start + [0.1, 0.1, 0.12]
            path, acts, prev = [start], [], np.zeros(3)
            for n in _segments(rng, steps):
                goal = rng.uniform(low, high)
                gap = rotate_inv(quat, goal - path[-1]) / scale
                mag = min(rng.uniform(0.1, 0.6), np.linalg.norm(gap) / (0.4 * n))
                knot = np.clip(gap / max(np.linalg.norm(gap), 1e-9) * mag, -1.0, 1.0)
                for i in range(n):
                    a = np.zeros(adim, np.float32)
                    a[:3] = prev + (knot - prev) * (i + 1) / n
                    a[-1] = 1.0  # gripper open
                    env.step(a)
                    path.append(agent.tcp.pose.p[0].cpu().numpy().astype(np.float64))
                    acts.append(a)
                prev = knot
            path_arr, acts_arr = np.asarray(path), np.asarray(acts, np.float64)
            cmds.append(scale * rotate(quat, acts_arr[:, :3]))
            deltas.append(np.diff(path_arr, axis=0))
            paths.append(path_arr)
            acts_all.append(acts_arr)
            quats.append(quat)
    finally:
        env.close()
    c, d, gain = _least_squares_gain(cmds, deltas)

    def predict(ep: int, s: int) -> np.ndarray:
        p = integrate_ee_delta_pos(
            paths[ep][s], acts_all[ep][s : s + window], gain=gain, scale=scale, base_quat_wxyz=quats[ep]
        )
        return p[-1]

    errs = _window_errors(paths, predict, window)
    return _fit_report(c, d, gain, errs, env_id, control_mode)


def calibrate_joint_gain(
    env_id: str = "PickCube-v1",
    *,
    num_episodes: int = 3,
    steps: int = 30,
    seed: int = 0,
    window: int = 8,
    kinematics: PandaKinematics | None = None,
) -> dict[str, Any]:
    """Fit the ``pd_joint_delta_pos`` gain by least squares on random commands in a real env.

    As :func:`calibrate_ee_gain`, in joint space: segments of 4-10 steps ramp the arm command
    to a knot pointing towards a random joint target within ±0.25 rad of the reset pose
    (largest joint's magnitude in [0.1, 0.6], less if a 0.4 gain would overshoot);
    ``gain = sum(c . d) / sum(c . c)`` over commanded
    joint steps ``c = scale * a[:7]`` and realised ones ``d``. The score integrates the joint model
    from the real joints at each window start and compares the FK TCP with the real TCP.

    Args:
        env_id: a ManiSkill3 task with a Panda.
        num_episodes: episodes to roll out.
        steps: control steps per episode.
        seed: first reset seed and the command stream's seed.
        window: chunk length for the endpoint score.
        kinematics: robot model; None builds :class:`PandaKinematics`.

    Returns:
        dict with ``gain``, ``cosine``, ``median_error_m``, ``max_error_m`` (TCP, world),
        ``num_steps``, ``env_id``, ``control_mode``.

    Example:
        >>> result = calibrate_joint_gain(num_episodes=1, steps=16)  # one real CPU env, ~1 s
        >>> 0.3 < result["gain"] < 0.5, result["median_error_m"] < 0.02
        (True, True)
    """
    if num_episodes < 1 or steps <= window:
        raise ValueError(f"need `num_episodes` >= 1 and `steps` > `window`, got {num_episodes}, {steps}")
    kin = PandaKinematics() if kinematics is None else kinematics
    scale = 0.1
    rng = np.random.default_rng(seed)
    env = _make_env(env_id, "pd_joint_delta_pos")
    try:
        cmds, deltas, tcps, qposs, acts_all, bases = [], [], [], [], [], []
        for ep in range(num_episodes):
            env.reset(seed=seed + ep)
            agent = env.unwrapped.agent
            base = agent.robot.pose.raw_pose[0].cpu().numpy().astype(np.float64)
            q0 = agent.robot.get_qpos()[0].cpu().numpy().astype(np.float64)
            qs, tcp, acts = [q0], [agent.tcp.pose.p[0].cpu().numpy().astype(np.float64)], []
            prev = np.zeros(7)
            for n in _segments(rng, steps):
                goal = q0[:7] + rng.uniform(-0.25, 0.25, 7)
                gap = (goal - qs[-1][:7]) / scale
                mag = min(rng.uniform(0.1, 0.6), np.abs(gap).max() / (0.4 * n))
                knot = gap / max(np.abs(gap).max(), 1e-9) * mag
                for i in range(n):
                    a = np.r_[prev + (knot - prev) * (i + 1) / n, 1.0].astype(np.float32)
                    env.step(a)
                    qs.append(agent.robot.get_qpos()[0].cpu().numpy().astype(np.float64))
                    tcp.append(agent.tcp.pose.p[0].cpu().numpy().astype(np.float64))
                    acts.append(a)
                prev = knot
            q_arr, acts_arr = np.asarray(qs), np.asarray(acts, np.float64)
            cmds.append(scale * acts_arr[:, :7])
            deltas.append(np.diff(q_arr[:, :7], axis=0))
            tcps.append(np.asarray(tcp))
            qposs.append(q_arr)
            acts_all.append(acts_arr)
            bases.append(base)
    finally:
        env.close()
    c, d, gain = _least_squares_gain(cmds, deltas)

    def predict(ep: int, s: int) -> np.ndarray:
        p = kin.tcp_path_from_joint_deltas(
            qposs[ep][s], acts_all[ep][s : s + window], bases[ep], gain=gain, scale=scale
        )
        return p[-1]

    errs = _window_errors(tcps, predict, window)
    return _fit_report(c, d, gain, errs, env_id, "pd_joint_delta_pos")
