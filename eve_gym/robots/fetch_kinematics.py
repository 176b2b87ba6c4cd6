"""Forward kinematics, Jacobians and damped-least-squares IK for ManiSkill's Fetch (pure functions).

The chain is read with ``pytorch_kinematics`` from the URDF ManiSkill simulates
(``mani_skill/assets/robots/fetch/fetch.urdf``), from its root link to ``gripper_link``
(ManiSkill's ``agent.tcp`` for Fetch). It has 11 joints, in chain order::

    root_x_axis_joint, root_y_axis_joint, root_z_rotation_joint,      # the mobile base (3)
    torso_lift_joint,                                                   # the body's torso (1)
    shoulder_pan_joint ... wrist_roll_joint                             # the arm (7)

so FK gives the TCP in the frame of the robot's root (``agent.robot.pose``, fixed at spawn), and
the base's planar motion is part of the chain. ManiSkill orders the 15 simulated joints
differently (breadth first); :func:`chain_qpos` picks the chain's 11 from a (..., 15) qpos.
``tests/robots/test_fetch_kinematics.py`` pins :func:`fk` against the simulator's own link poses.

All maths runs in float64 on the CPU; inputs may be numpy or torch; outputs are numpy.

Example:
    >>> import numpy as np
    >>> kin = FetchKinematics()
    >>> kin.joint_names[:4]
    ['root_x_axis_joint', 'root_y_axis_joint', 'root_z_rotation_joint', 'torso_lift_joint']
    >>> pos, quat = kin.fk(np.zeros(11))
    >>> pos.shape, quat.shape
    ((3,), (4,))
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
from typing import Any

import numpy as np
import torch

__all__ = [
    "ARM_JOINTS",
    "BASE_JOINTS",
    "CHAIN_JOINTS",
    "MANISKILL_QPOS_ORDER",
    "FetchKinematics",
    "chain_qpos",
    "dls_step",
    "fetch_urdf_path",
    "rotation_error",
]

BASE_JOINTS = ("root_x_axis_joint", "root_y_axis_joint", "root_z_rotation_joint")
ARM_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "upperarm_roll_joint",
    "elbow_flex_joint",
    "forearm_roll_joint",
    "wrist_flex_joint",
    "wrist_roll_joint",
)
CHAIN_JOINTS = (*BASE_JOINTS, "torso_lift_joint", *ARM_JOINTS)
MANISKILL_QPOS_ORDER = (
    "root_x_axis_joint", "root_y_axis_joint", "root_z_rotation_joint", "torso_lift_joint",
    "head_pan_joint", "shoulder_pan_joint", "head_tilt_joint", "shoulder_lift_joint",
    "upperarm_roll_joint", "elbow_flex_joint", "forearm_roll_joint", "wrist_flex_joint",
    "wrist_roll_joint", "r_gripper_finger_joint", "l_gripper_finger_joint",
)
"""The order of ``agent.robot.get_qpos()`` for ManiSkill 3.0.1's Fetch (its active joints);
the kinematics test checks it against ``robot.get_active_joints()``."""
_CHAIN_IDX = [MANISKILL_QPOS_ORDER.index(n) for n in CHAIN_JOINTS]
ARM_SLICE = slice(4, 11)
"""The arm joints' positions within the 11-joint chain vector."""


def fetch_urdf_path() -> str:
    """Path of ManiSkill's Fetch URDF (``mani_skill/assets/robots/fetch/fetch.urdf``).

    Example:
        >>> fetch_urdf_path().endswith(os.path.join("robots", "fetch", "fetch.urdf"))
        True
    """
    import mani_skill  # noqa: PLC0415  keeps mani_skill off the steering stack's import (eve_gym.stack, eve_gym.verifiers)

    return os.path.join(os.path.dirname(mani_skill.__file__), "assets", "robots", "fetch", "fetch.urdf")


def chain_qpos(qpos: Any) -> np.ndarray:
    """The 11 chain joints (base 3, torso, arm 7) from ManiSkill's (..., 15) Fetch qpos.

    Raises:
        ValueError: If the last axis is not 15 long.

    Example:
        >>> chain_qpos(np.arange(15.0)).tolist()
        [0.0, 1.0, 2.0, 3.0, 5.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0]
    """
    q = _np(qpos)
    if q.shape[-1] != len(MANISKILL_QPOS_ORDER):
        raise ValueError(f"`qpos` must end in {len(MANISKILL_QPOS_ORDER)} joints, got shape {q.shape}")
    return q[..., _CHAIN_IDX]


def rotation_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,) that turns rotation matrix ``current`` into ``target`` (world frame).

    Example:
        >>> np.allclose(rotation_error(np.eye(3), np.eye(3)), 0)
        True
    """
    r = target @ current.T
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-9:  # a half turn: take the axis from the symmetric part
        w, v = np.linalg.eigh((r + np.eye(3)) / 2)
        return v[:, -1] * angle
    return axis / norm * angle


def dls_step(
    jacobian: np.ndarray, error: np.ndarray, *, damping: float = 0.05, max_step: float | None = None,
    nullspace: np.ndarray | None = None,
) -> np.ndarray:
    """One damped-least-squares step ``J^T (J J^T + damping^2 I)^-1 e``, its max-norm clipped.

    Args:
        jacobian: (m, n) task Jacobian.
        error: (m,) task-space error.
        damping: The damping factor (>= 0).
        max_step: Largest absolute joint change; the whole step is scaled down to it.
        nullspace: Optional (n,) joint motion projected onto the task's null space
            (``(I - J^+ J) nullspace``) and added, e.g. a pull towards a rest posture.

    Example:
        >>> dls_step(np.eye(2), np.array([1.0, 0.0]), damping=0.0).tolist()
        [1.0, 0.0]
    """
    if damping < 0:
        raise ValueError(f"`damping` must be >= 0, got {damping}")
    j = np.asarray(jacobian, np.float64)
    e = np.asarray(error, np.float64)
    pinv = j.T @ np.linalg.inv(j @ j.T + damping**2 * np.eye(j.shape[0]))
    dq = pinv @ e
    if nullspace is not None:
        dq = dq + (np.eye(j.shape[1]) - pinv @ j) @ np.asarray(nullspace, np.float64)
    if max_step is not None:
        peak = np.abs(dq).max()
        if peak > max_step:
            dq = dq * (max_step / peak)
    return dq


class FetchKinematics:
    """FK and Jacobians of Fetch's 11-joint chain root -> ``gripper_link`` (see the module doc)."""

    def __init__(self, urdf_path: str | None = None, ee_link: str = "gripper_link") -> None:
        import pytorch_kinematics as pk  # noqa: PLC0415  keeps pytorch_kinematics off the steering stack's import (eve_gym.stack, eve_gym.verifiers)

        path = fetch_urdf_path() if urdf_path is None else urdf_path
        if not os.path.isfile(path):
            raise FileNotFoundError(f"`urdf_path` {path!r} does not exist")
        with open(path, "rb") as f:
            urdf = f.read()
        with contextlib.redirect_stderr(io.StringIO()):  # the parser warns on unknown attributes
            chain = pk.build_serial_chain_from_urdf(urdf, ee_link)
        self.chain = chain.to(dtype=torch.float64)
        self.joint_names: list[str] = list(self.chain.get_joint_parameter_names())
        if tuple(self.joint_names) != CHAIN_JOINTS:
            raise ValueError(f"expected the chain {CHAIN_JOINTS}, got {self.joint_names}")
        low, high = self.chain.get_joint_limits()
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)

    def fk_matrix(self, q: Any) -> np.ndarray:
        """(..., 4, 4) TCP pose in the robot's root frame for (..., 11) chain joints."""
        qt = torch.as_tensor(_np(q), dtype=torch.float64)
        if qt.shape[-1] != len(CHAIN_JOINTS):
            raise ValueError(f"`q` must end in {len(CHAIN_JOINTS)} chain joints, got shape {tuple(qt.shape)}")
        lead = qt.shape[:-1]
        m = self.chain.forward_kinematics(qt.reshape(-1, len(CHAIN_JOINTS))).get_matrix()
        return m.reshape(*lead, 4, 4).numpy()

    def fk(self, q: Any) -> tuple[np.ndarray, np.ndarray]:
        """TCP ``(position (..., 3), quaternion wxyz (..., 4))`` in the robot's root frame."""
        import pytorch_kinematics as pk  # noqa: PLC0415  keeps pytorch_kinematics off the steering stack's import (eve_gym.stack, eve_gym.verifiers)

        m = self.fk_matrix(q)
        quat = pk.matrix_to_quaternion(torch.as_tensor(m[..., :3, :3])).numpy()
        return m[..., :3, 3], quat

    def jacobian(self, q: Any) -> np.ndarray:
        """(6, 11) geometric Jacobian (linear then angular, root frame) at one (11,) configuration."""
        qt = torch.as_tensor(_np(q), dtype=torch.float64).reshape(1, len(CHAIN_JOINTS))
        return self.chain.jacobian(qt)[0].numpy()

    @functools.cached_property
    def arm_low_high(self) -> tuple[np.ndarray, np.ndarray]:
        """The arm joints' URDF limits (continuous joints get +-inf)."""
        low, high = self.low[ARM_SLICE].copy(), self.high[ARM_SLICE].copy()
        same = low >= high
        low[same], high[same] = -np.inf, np.inf
        return low, high

    def arm_ik_step(
        self,
        q: Any,
        target_pos: np.ndarray,
        target_rot: np.ndarray | None = None,
        *,
        rot_weight: float = 0.3,
        damping: float = 0.05,
        max_step: float = 0.1,
        rest: np.ndarray | None = None,
        rest_gain: float = 0.1,
    ) -> np.ndarray:
        """One DLS step (7,) of the arm joints towards a TCP target in the root frame.

        Args:
            q: (11,) chain joints.
            target_pos: (3,) target TCP position.
            target_rot: Optional (3, 3) target TCP rotation; None controls the position only.
            rot_weight: Weight of the orientation error (rad) against the position error (m).
            damping: DLS damping.
            max_step: Largest joint change per step in rad (``pd_joint_delta_pos``'s 0.1).
            rest: Optional (7,) arm posture that the task's null space is pulled towards.
            rest_gain: Fraction of the way to ``rest`` asked for per step (in the null space).
        """
        q = _np(q).astype(np.float64)
        m = self.fk_matrix(q)
        jac = self.jacobian(q)[:, ARM_SLICE]
        err = np.asarray(target_pos, np.float64) - m[:3, 3]
        if target_rot is None:
            j, e = jac[:3], err
        else:
            j = np.concatenate([jac[:3], rot_weight * jac[3:]])
            e = np.concatenate([err, rot_weight * rotation_error(m[:3, :3], np.asarray(target_rot))])
        pull = None if rest is None else rest_gain * (np.asarray(rest, np.float64) - q[ARM_SLICE])
        dq = dls_step(j, e, damping=damping, max_step=max_step, nullspace=pull)
        low, high = self.arm_low_high
        return np.clip(q[ARM_SLICE] + dq, low, high) - q[ARM_SLICE]


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)
