"""Decode candidate action chunks into predicted world TCP paths, per ManiSkill control mode.

A verifier that draws or scores candidate chunks needs each chunk as a path of the tool centre
point (TCP) in the world: end-effector modes integrate the commands
(:func:`eve_gym.ops.ee_control.integrate_ee_delta_pos`), the joint mode runs the joint-delta model
through the Panda's forward kinematics
(:meth:`eve_gym.robots.panda.PandaKinematics.tcp_path_from_joint_deltas`).
"""

from __future__ import annotations

from typing import Literal

from eve_gym.ops.ee_control import integrate_ee_delta_pos
from eve_gym.ops.rotations import Array, as_like, is_torch
from eve_gym.robots.panda import PandaKinematics

__all__ = ["SUPPORTED_CONTROL_MODES", "ControlMode", "PathDecoder", "make_path_decoder"]

ControlMode = Literal["pd_ee_delta_pos", "pd_ee_delta_pose", "pd_joint_delta_pos"]
SUPPORTED_CONTROL_MODES: tuple[str, ...] = (
    "pd_ee_delta_pos",
    "pd_ee_delta_pose",
    "pd_joint_delta_pos",
)
"""Control modes :func:`make_path_decoder` can decode."""


class PathDecoder:
    """Callable that decodes candidate action chunks into predicted world TCP paths.

    Build it with :func:`make_path_decoder`. Calling it runs the model of ``control_mode``
    (:func:`integrate_ee_delta_pos`, or :meth:`PandaKinematics.tcp_path_from_joint_deltas`).

    Example:
        >>> import numpy as np
        >>> decode = make_path_decoder("pd_ee_delta_pos", gain=0.5)
        >>> chunks = np.zeros((2, 3, 4)); chunks[1, :, 1] = 1.0
        >>> tcp_pose = np.r_[0.1, 0.0, 0.2, 1, 0, 0, 0]
        >>> paths = decode(chunks, tcp_pose, np.zeros(9), np.r_[-0.615, 0, 0, 1, 0, 0, 0])
        >>> paths.shape, np.round(paths[1, -1], 3).tolist()
        ((2, 4, 3), [0.1, 0.15, 0.2])
    """

    def __init__(
        self,
        control_mode: ControlMode,
        *,
        gain: float,
        scale: float = 0.1,
        kinematics: PandaKinematics | None = None,
    ) -> None:
        """Validate and store the model.

        Args:
            control_mode: one of :data:`SUPPORTED_CONTROL_MODES`.
            gain: realised fraction of each command per step (:data:`EE_DELTA_POS_GAIN` or
                :data:`JOINT_DELTA_POS_GAIN`).
            scale: metres (ee modes) or radians (joint mode) per unit command.
            kinematics: the robot model for the joint mode; None builds :class:`PandaKinematics`.
        """
        if control_mode not in SUPPORTED_CONTROL_MODES:
            raise ValueError(
                f"`control_mode` {control_mode!r} is not supported; "
                f"supported: {', '.join(SUPPORTED_CONTROL_MODES)}"
            )
        if gain <= 0:
            raise ValueError(f"`gain` must be > 0, got {gain}")
        self.control_mode = control_mode
        self.gain = float(gain)
        self.scale = float(scale)
        self.kinematics = kinematics
        if control_mode == "pd_joint_delta_pos" and kinematics is None:
            self.kinematics = PandaKinematics()

    def __call__(self, chunks: Array, tcp_pose: Array, qpos: Array, base_pose: Array) -> Array:
        """Decode chunks.

        Args:
            chunks: (..., N, H, A) float candidate chunks (e.g. K candidates of one env).
            tcp_pose: (..., 7) float world TCP pose now (ee modes start from its position).
            qpos: (..., 7 or 9) float joint positions now (joint mode).
            base_pose: (..., 7) float robot root pose in the world.

        Returns:
            (..., N, H+1, 3) float predicted world TCP positions, the current one first.
        """
        if self.control_mode == "pd_joint_delta_pos":
            q = qpos[..., None, :]
            pose = base_pose[..., None, :]
            path = self.kinematics.tcp_path_from_joint_deltas(
                q, chunks, pose, gain=self.gain, scale=self.scale
            )
            if is_torch(chunks):
                return as_like(path, chunks)
            return path.detach().cpu().numpy() if is_torch(path) else path
        return integrate_ee_delta_pos(
            tcp_pose[..., None, :3],
            chunks,
            gain=self.gain,
            scale=self.scale,
            base_quat_wxyz=base_pose[..., None, 3:7],
        )


def make_path_decoder(
    control_mode: ControlMode,
    *,
    gain: float,
    scale: float = 0.1,
    kinematics: PandaKinematics | None = None,
) -> PathDecoder:
    """Build the chunk -> TCP path decoder for a ManiSkill control mode.

    Args:
        control_mode: ``"pd_ee_delta_pos"``, ``"pd_ee_delta_pose"`` (translation only) or
            ``"pd_joint_delta_pos"``.
        gain: realised fraction of each command per step.
        scale: metres or radians per unit command (0.1 for the Panda's delta controllers).
        kinematics: robot model for the joint mode; None builds :class:`PandaKinematics`.

    Returns:
        A :class:`PathDecoder`: ``decode(chunks, tcp_pose, qpos, base_pose) -> paths``.

    Raises:
        ValueError: for an unsupported ``control_mode`` (the message lists the supported ones).

    Example:
        >>> make_path_decoder("pd_joint_pos", gain=1.0)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: `control_mode` 'pd_joint_pos' is not supported; supported: pd_ee_delta_pos, ...
    """
    return PathDecoder(control_mode, gain=gain, scale=scale, kinematics=kinematics)
