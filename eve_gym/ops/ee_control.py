"""End-effector delta control: integrate ``pd_ee_delta_pos`` commands, and their inverse.

ManiSkill3's Panda ``pd_ee_delta_pos`` and the translation part of ``pd_ee_delta_pose``: a
normalised command ``a`` in [-1, 1] asks for ``scale * a`` metres (``scale`` = 0.1) relative to
the current TCP, in the robot root frame. The PD loop does not reach that target within one
control step; we model the realised step as ``gain * scale * R_base @ a``
(:func:`integrate_ee_delta_pos`), with the gain fitted on a real env by
:func:`eve_gym.robots.controller_gain.calibrate_ee_gain` (the Panda's:
:data:`eve_gym.robots.panda.EE_DELTA_POS_GAIN`).

The gain is a first-order model, with no state: the arm's inertia makes the realised motion lag a
changing command, which a single gain cannot express. Measured 8-step endpoint errors:
motion-planned demos ~3 mm median (1 cm worst); smooth commands of amplitude 0.25 on every axis
~1 cm; 0.4 ~1.5-2 cm. Frames: positions are metres; quaternions are ``wxyz``.
"""

from __future__ import annotations

import numpy as np
import torch

from eve_gym.ops.rotations import Array, as_like, is_torch, rotate, rotate_inv

__all__ = ["displacement_to_ee_actions", "integrate_ee_delta_pos"]


def integrate_ee_delta_pos(
    start_pos: Array,
    actions: Array,
    *,
    gain: float,
    scale: float = 0.1,
    base_quat_wxyz: Array | None = None,
) -> Array:
    """Integrate ``pd_ee_delta_pos`` (or ``pd_ee_delta_pose``) commands into world TCP positions.

    Model (one control step ``t``): ``p[t+1] = p[t] + gain * scale * R_base @ clip(a[t, :3])``,
    where ``R_base`` turns the robot root frame into the world. Only the first three action dims
    are read, so the rotation and gripper dims of ``pd_ee_delta_pose`` chunks are ignored
    (rotations there are about the TCP and do not move it).

    Args:
        start_pos: (..., 3) float world TCP position before the first action.
        actions: (..., H, A) float normalised actions, A >= 3; clipped to [-1, 1] as the
            controller does.
        gain: realised fraction of each command per step (:data:`EE_DELTA_POS_GAIN`).
        scale: metres per unit command (the controller's ``pos_upper``, 0.1 for the Panda).
        base_quat_wxyz: (..., 4) float root orientation in the world; None = identity.

    Returns:
        (..., H+1, 3) float world TCP positions, the start position first.

    Example:
        >>> import numpy as np
        >>> path = integrate_ee_delta_pos(np.zeros(3), np.tile([1.0, 0, -2.0, 1], (4, 1)), gain=0.5)
        >>> np.round(path[:, [0, 2]], 3).tolist()
        [[0.0, 0.0], [0.05, -0.05], [0.1, -0.1], [0.15, -0.15], [0.2, -0.2]]
    """
    if actions.shape[-1] < 3:
        raise ValueError(f"`actions` needs >= 3 dims in its last axis, got {tuple(actions.shape)}")
    if is_torch(actions):
        start = torch.as_tensor(start_pos, dtype=actions.dtype, device=actions.device)
        cmd = actions[..., :3].clamp(-1.0, 1.0)
        quat = (
            None
            if base_quat_wxyz is None
            else torch.as_tensor(base_quat_wxyz, dtype=actions.dtype, device=actions.device)[..., None, :]
        )
        steps = gain * scale * rotate(quat, cmd)
        zero = torch.zeros_like(steps[..., :1, :])
        return start[..., None, :] + torch.cat([zero, steps], -2).cumsum(-2)
    actions = np.asarray(actions, dtype=np.float64)
    start = np.asarray(start_pos, dtype=np.float64)
    cmd = np.clip(actions[..., :3], -1.0, 1.0)
    quat = None if base_quat_wxyz is None else np.asarray(base_quat_wxyz, np.float64)[..., None, :]
    steps = gain * scale * rotate(quat, cmd)
    zero = np.zeros_like(steps[..., :1, :])
    return start[..., None, :] + np.cumsum(np.concatenate([zero, steps], -2), -2)


def displacement_to_ee_actions(
    displacement_world: Array,
    H: int,
    *,
    gain: float,
    scale: float = 0.1,
    base_quat_wxyz: Array | None = None,
    action_dim: int = 4,
    gripper_index: int = -1,
    gripper_cmd: float | None = None,
) -> tuple[Array, Array]:
    """Spread a desired world TCP displacement evenly over ``H`` end-effector delta commands.

    The inverse of :func:`integrate_ee_delta_pos`: each step commands
    ``R_base^T @ displacement / (H * gain * scale)``, clipped to [-1, 1]. A displacement larger
    than ``H * gain * scale`` per axis is therefore cut short (the clip keeps the command legal).
    Use ``action_dim=4`` for ``pd_ee_delta_pos`` and 7 for ``pd_ee_delta_pose`` (rotation dims 0).

    Args:
        displacement_world: (..., 3) float desired TCP displacement in metres, world frame.
        H: number of control steps (``chunk_size``), >= 1.
        gain: realised fraction of each command per step (:data:`EE_DELTA_POS_GAIN`).
        scale: metres per unit command (0.1 for the Panda).
        base_quat_wxyz: (..., 4) float root orientation in the world; None = identity.
        action_dim: A, the controller's action size (>= 3).
        gripper_index: which action dim is the gripper (default the last).
        gripper_cmd: gripper command written to every step, or None to leave it 0 and unmasked.

    Returns:
        ``(traj, mask)``: (..., H, A) float32 actions and (..., H, A) bool, True on the entries
        this mapping specifies (the three translation dims, plus the gripper if ``gripper_cmd``
        is given). numpy or torch, following ``displacement_world``.

    Example:
        >>> import numpy as np
        >>> traj, mask = displacement_to_ee_actions(np.array([0.04, 0.0, -0.4]), 4, gain=0.5)
        >>> traj[0].tolist(), mask[0].tolist()
        ([0.20000000298023224, 0.0, -1.0, 0.0], [True, True, True, False])
    """
    if H < 1:
        raise ValueError(f"`H` must be >= 1, got {H}")
    if action_dim < 3:
        raise ValueError(f"`action_dim` must be >= 3, got {action_dim}")
    if gain <= 0 or scale <= 0:
        raise ValueError(f"`gain` and `scale` must be > 0, got gain={gain}, scale={scale}")
    use_torch = is_torch(displacement_world)
    disp = displacement_world if use_torch else np.asarray(displacement_world, np.float64)
    quat = None
    if base_quat_wxyz is not None:
        quat = as_like(base_quat_wxyz, disp)
    cmd = rotate_inv(quat, disp) / (H * gain * scale)
    lead = tuple(cmd.shape[:-1])
    g = gripper_index % action_dim
    if g < 3:
        raise ValueError(f"`gripper_index` {gripper_index} collides with the translation dims")
    if use_torch:
        traj = torch.zeros(*lead, H, action_dim, dtype=torch.float32, device=disp.device)
        traj[..., :3] = cmd.clamp(-1.0, 1.0).to(torch.float32)[..., None, :]
        mask = torch.zeros(*lead, H, action_dim, dtype=torch.bool, device=disp.device)
    else:
        traj = np.zeros((*lead, H, action_dim), np.float32)
        traj[..., :3] = np.clip(cmd, -1.0, 1.0)[..., None, :]
        mask = np.zeros((*lead, H, action_dim), bool)
    mask[..., :3] = True
    if gripper_cmd is not None:
        traj[..., g] = gripper_cmd
        mask[..., g] = True
    return traj, mask
