"""Quaternions and rotations on numpy or torch arrays (wxyz, SAPIEN/ManiSkill order).

Small helpers shared by the camera, end-effector and kinematics maths in :mod:`eve_gym.ops`:
every function takes numpy or torch and returns the same type.

Example:
    >>> import numpy as np
    >>> q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])  # +90 degrees about z
    >>> np.round(rotate(q, np.array([1.0, 0, 0])), 6).tolist()
    [0.0, 1.0, 0.0]
    >>> np.round(rotate_inv(q, rotate(q, np.array([0.3, -0.2, 0.1]))), 6).tolist()
    [0.3, -0.2, 0.1]
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["Array", "as_like", "is_torch", "quat_to_matrix", "rotate", "rotate_inv"]

Array = Any  # np.ndarray | torch.Tensor


def is_torch(x: Array) -> bool:
    return isinstance(x, torch.Tensor)


def quat_to_matrix(quat_wxyz: Array) -> Array:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) wxyz, numpy or torch."""
    if is_torch(quat_wxyz):
        xp, q = torch, quat_wxyz / torch.linalg.norm(quat_wxyz, dim=-1, keepdim=True)
    else:
        xp, q = np, quat_wxyz / np.linalg.norm(quat_wxyz, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    ]
    m = xp.stack(rows, -1)
    return m.reshape(*m.shape[:-1], 3, 3)


def rotate(quat_wxyz: Array | None, vec: Array) -> Array:
    """Rotate vectors (..., 3) by quaternions broadcastable to (..., 4); None is the identity."""
    if quat_wxyz is None:
        return vec
    rot = quat_to_matrix(quat_wxyz)
    return (rot @ vec[..., None])[..., 0]


def rotate_inv(quat_wxyz: Array | None, vec: Array) -> Array:
    """Rotate vectors (..., 3) by the inverse of quaternions (..., 4); None is the identity."""
    if quat_wxyz is None:
        return vec
    rot = quat_to_matrix(quat_wxyz)
    rot_t = rot.transpose(-1, -2) if is_torch(rot) else np.swapaxes(rot, -1, -2)
    return (rot_t @ vec[..., None])[..., 0]


def as_like(x: Array, ref: Array) -> Array:
    """``x`` as the array type (and, for torch, the float dtype and device) of ``ref``."""
    if is_torch(ref):
        dtype = ref.dtype if ref.is_floating_point() else torch.get_default_dtype()
        return torch.as_tensor(x, dtype=dtype, device=ref.device)
    return np.asarray(x, dtype=np.result_type(np.asarray(ref).dtype, np.float32))
