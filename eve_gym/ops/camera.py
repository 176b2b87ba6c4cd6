"""Pinhole projection of world points to pixels with ManiSkill's OpenCV camera matrices.

Camera matrices follow ManiSkill's ``obs["sensor_param"][cam]`` (``intrinsic_cv`` 3x3,
``extrinsic_cv`` 3x4 world -> OpenCV camera); positions are metres.
"""

from __future__ import annotations

import numpy as np
import torch

from eve_gym.ops.rotations import Array, as_like, is_torch

__all__ = ["project_points"]


def project_points(points: Array, intrinsic_cv: Array, extrinsic_cv: Array) -> Array:
    """Project world points to pixel coordinates with an OpenCV pinhole camera.

    Computes ``[u*z, v*z, z] = K @ E @ [p, 1]`` and divides by the depth ``z``; ``u`` runs along
    image columns and ``v`` along rows (index an image as ``img[v, u]``). Points at depth <= 0
    (behind or on the camera plane) come back as NaN.

    Args:
        points: (*C, ..., 3) float world points, numpy or torch.
        intrinsic_cv: (*C, 3, 3) float ``K`` (``obs["sensor_param"][cam]["intrinsic_cv"]``).
        extrinsic_cv: (*C, 3, 4) float world->camera ``E`` (``...["extrinsic_cv"]``). The leading
            camera dims ``*C`` (e.g. ManiSkill's ``num_envs``) must lead ``points`` too.

    Returns:
        (*C, ..., 2) float pixels ``(u, v)``, the array type of ``points``.

    Example:
        >>> import numpy as np
        >>> K = np.array([[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]])
        >>> E = np.hstack([np.eye(3), np.zeros((3, 1))])
        >>> project_points(np.array([[0, 0, 1.0], [0.1, -0.2, 2.0], [0, 0, -1.0]]), K, E)
        array([[64., 64.],
               [69., 54.],
               [nan, nan]])
    """
    xp_torch = is_torch(points)
    K = as_like(intrinsic_cv, points)
    E = as_like(extrinsic_cv, points)
    lead = tuple(E.shape[:-2])
    if tuple(points.shape[: len(lead)]) != lead:
        raise ValueError(
            f"`points` must lead with the camera batch dims {lead}, got shape {tuple(points.shape)}"
        )
    inner = tuple(points.shape[len(lead) : -1])
    flat = points.reshape(*lead, -1, 3)
    ones = torch.ones_like(flat[..., :1]) if xp_torch else np.ones_like(flat[..., :1])
    homo = torch.cat([flat, ones], -1) if xp_torch else np.concatenate([flat, ones], -1)
    swap = (lambda m: m.transpose(-1, -2)) if xp_torch else (lambda m: np.swapaxes(m, -1, -2))
    cam = homo @ swap(E)  # (*C, M, 3) camera frame
    pix = cam @ swap(K)
    depth = cam[..., 2:3]
    if xp_torch:
        uv = pix[..., :2] / pix[..., 2:3]
        uv = torch.where(depth > 0, uv, torch.full_like(uv, float("nan")))
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pix[..., :2] / pix[..., 2:3]
        uv = np.where(depth > 0, uv, np.nan)
    return uv.reshape(*lead, *inner, 2)
