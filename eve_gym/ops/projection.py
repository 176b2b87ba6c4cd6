"""Decode action chunks into TCP paths, map displacements to actions, and project to pixels.

A verifier that draws or scores candidate chunks needs each chunk as a path of the tool centre
point (TCP) in the world, and a pixel position for each waypoint; a primitive verifier ("move 5 cm
left") needs the reverse map, from a displacement to an action chunk. This module holds that maths
for ManiSkill3's Panda controllers:

- ``pd_ee_delta_pos`` and the translation part of ``pd_ee_delta_pose``: a normalised command
  ``a`` in [-1, 1] asks for ``scale * a`` metres (``scale`` = 0.1) relative to the current TCP, in
  the robot root frame. The PD loop does not reach that target within one control step; we model
  the realised step as ``gain * scale * R_base @ a`` (:func:`integrate_ee_delta_pos`), with the
  gain fitted on a real env by :func:`calibrate_ee_gain` (:data:`EE_DELTA_POS_GAIN`).
- ``pd_joint_delta_pos``: arm command ``a`` in [-1, 1] asks for ``scale * a`` rad per joint
  (``scale`` = 0.1) relative to the current joint positions; we model the realised joint step as
  ``gain * scale * a`` (:data:`JOINT_DELTA_POS_GAIN`, :func:`calibrate_joint_gain`) and map joints
  to the TCP with the Panda URDF (:class:`PandaKinematics`).

Both gains are first-order models, with no state: the arm's inertia makes the realised motion
lag a changing command (from rest, the first step realises 0.25-0.34 of a joint command instead of
0.39), which a single gain cannot express. Measured 8-step endpoint errors: motion-planned demos
~3 mm median (1 cm worst); smooth commands of amplitude 0.25 on every axis ~1 cm; 0.4 ~1.5-2 cm.

Frames: positions are metres; quaternions are ``wxyz`` (SAPIEN/ManiSkill); a pose is ``(7,)`` =
position then quaternion; camera matrices follow ManiSkill's ``obs["sensor_param"][cam]``
(``intrinsic_cv`` 3x3, ``extrinsic_cv`` 3x4 world -> OpenCV camera).
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
import torch

__all__ = [
    "EE_DELTA_POS_GAIN",
    "JOINT_DELTA_POS_GAIN",
    "SUPPORTED_CONTROL_MODES",
    "PandaKinematics",
    "PathDecoder",
    "calibrate_ee_gain",
    "calibrate_joint_gain",
    "displacement_to_ee_actions",
    "integrate_ee_delta_pos",
    "make_path_decoder",
    "panda_urdf_path",
    "project_points",
]

EE_DELTA_POS_GAIN: float = 0.39
"""Realised fraction of a ``pd_ee_delta_pos``/``pd_ee_delta_pose`` translation command per control
step on the Panda (PickCube-v1, CPU sim). ``calibrate_ee_gain(num_episodes=20, steps=40)`` gave
0.386 and 0.383 (seeds 0 and 100; cosine 0.99; 8-step endpoint error median 6 mm, max 2 cm);
least squares over motion-planned demos gave 0.391, and 8-step endpoints of those demos are
predicted to 2.7 mm median, 1 cm at worst. ``pd_ee_delta_pose`` gives the same value. It is
close to ``1 - exp(-dt * stiffness / damping) = 1 - exp(-0.05 * 1e3 / 1e2) = 0.393``,
the first-order response of the joint PD drives within one 50 ms control step. Recalibrate when
the robot, the controller gains or the control frequency change."""

JOINT_DELTA_POS_GAIN: float = 0.39
"""Realised fraction of a ``pd_joint_delta_pos`` arm command per control step on the Panda
(PickCube-v1, CPU sim): ``calibrate_joint_gain(num_episodes=20, steps=40)`` gave 0.390 (seeds 0
and 100; cosine 0.996; 8-step TCP endpoint error median 5 mm); least squares over motion-planned
demos gave 0.393 (their 8-step TCP endpoints predicted to 2.5 mm median, 1 cm at worst). These
are the same PD drives as in the end-effector modes, hence the same ~0.39. From rest the first step
realises only 0.25-0.34 of its command and the third about 0.39 (the arm's inertia)."""

ControlMode = Literal["pd_ee_delta_pos", "pd_ee_delta_pose", "pd_joint_delta_pos"]
SUPPORTED_CONTROL_MODES: tuple[str, ...] = (
    "pd_ee_delta_pos",
    "pd_ee_delta_pose",
    "pd_joint_delta_pos",
)
"""Control modes :func:`make_path_decoder` can decode."""

Array = Any  # np.ndarray | torch.Tensor


# --------------------------------------------------------------------------------------------- #
# Small array helpers (numpy and torch)
# --------------------------------------------------------------------------------------------- #
def _is_torch(x: Array) -> bool:
    return isinstance(x, torch.Tensor)


def _quat_to_matrix(quat_wxyz: Array) -> Array:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) wxyz, numpy or torch."""
    if _is_torch(quat_wxyz):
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


def _rotate(quat_wxyz: Array | None, vec: Array) -> Array:
    """Rotate vectors (..., 3) by quaternions broadcastable to (..., 4); None is the identity."""
    if quat_wxyz is None:
        return vec
    rot = _quat_to_matrix(quat_wxyz)
    return (rot @ vec[..., None])[..., 0]


def _rotate_inv(quat_wxyz: Array | None, vec: Array) -> Array:
    """Rotate vectors (..., 3) by the inverse of quaternions (..., 4); None is the identity."""
    if quat_wxyz is None:
        return vec
    rot = _quat_to_matrix(quat_wxyz)
    rot_t = rot.transpose(-1, -2) if _is_torch(rot) else np.swapaxes(rot, -1, -2)
    return (rot_t @ vec[..., None])[..., 0]


def _as_like(x: Array, ref: Array) -> Array:
    """``x`` as the array type (and, for torch, the float dtype and device) of ``ref``."""
    if _is_torch(ref):
        dtype = ref.dtype if ref.is_floating_point() else torch.get_default_dtype()
        return torch.as_tensor(x, dtype=dtype, device=ref.device)
    return np.asarray(x, dtype=np.result_type(np.asarray(ref).dtype, np.float32))


# --------------------------------------------------------------------------------------------- #
# Projection
# --------------------------------------------------------------------------------------------- #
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
    xp_torch = _is_torch(points)
    K = _as_like(intrinsic_cv, points)
    E = _as_like(extrinsic_cv, points)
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


# --------------------------------------------------------------------------------------------- #
# End-effector delta control
# --------------------------------------------------------------------------------------------- #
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
    if _is_torch(actions):
        start = torch.as_tensor(start_pos, dtype=actions.dtype, device=actions.device)
        cmd = actions[..., :3].clamp(-1.0, 1.0)
        quat = (
            None
            if base_quat_wxyz is None
            else torch.as_tensor(base_quat_wxyz, dtype=actions.dtype, device=actions.device)[..., None, :]
        )
        steps = gain * scale * _rotate(quat, cmd)
        zero = torch.zeros_like(steps[..., :1, :])
        return start[..., None, :] + torch.cat([zero, steps], -2).cumsum(-2)
    actions = np.asarray(actions, dtype=np.float64)
    start = np.asarray(start_pos, dtype=np.float64)
    cmd = np.clip(actions[..., :3], -1.0, 1.0)
    quat = None if base_quat_wxyz is None else np.asarray(base_quat_wxyz, np.float64)[..., None, :]
    steps = gain * scale * _rotate(quat, cmd)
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
    use_torch = _is_torch(displacement_world)
    disp = displacement_world if use_torch else np.asarray(displacement_world, np.float64)
    quat = None
    if base_quat_wxyz is not None:
        quat = _as_like(base_quat_wxyz, disp)
    cmd = _rotate_inv(quat, disp) / (H * gain * scale)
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


# --------------------------------------------------------------------------------------------- #
# Joint space
# --------------------------------------------------------------------------------------------- #
def panda_urdf_path() -> str:
    """Path of ManiSkill's Panda URDF (``mani_skill/assets/robots/panda/panda_v2.urdf``).

    Example:
        >>> panda_urdf_path().endswith(os.path.join("robots", "panda", "panda_v2.urdf"))
        True
    """
    import mani_skill

    return os.path.join(os.path.dirname(mani_skill.__file__), "assets", "robots", "panda", "panda_v2.urdf")


class PandaKinematics:
    """Forward kinematics, Jacobians and joint-delta decoding for ManiSkill's Panda.

    Built with ``pytorch_kinematics`` on the URDF ManiSkill simulates, as a serial chain from the
    root to ``ee_link``; it matches ``env.unwrapped.agent.tcp.pose`` to better than 1e-6 m. All
    maths runs in float64 on the CPU; inputs may be numpy or torch, and outputs follow the type of
    the first argument (torch outputs in that tensor's float dtype and device).

    The joint-delta model is that of ``pd_joint_delta_pos``: each control step moves the arm
    joints by ``gain * scale * clip(a[:7])`` (then clamps to the URDF limits); the gripper dim is
    an absolute finger target and does not move the TCP.

    Example:
        >>> import numpy as np
        >>> kin = PandaKinematics()
        >>> q = np.array([0.0, np.pi / 8, 0, -5 * np.pi / 8, 0, 3 * np.pi / 4, np.pi / 4, 0.04, 0.04])
        >>> pos, quat = kin.fk(q)
        >>> np.round(pos, 3).tolist()
        [0.615, 0.0, 0.17]
        >>> path = kin.tcp_path_from_joint_deltas(q, np.zeros((3, 8)), np.r_[-0.615, 0, 0, 1, 0, 0, 0])
        >>> path.shape, np.abs(path - [0.0, 0.0, 0.17]).max() < 1e-3
        ((4, 3), True)
    """

    arm_dof: int = 7

    def __init__(self, urdf_path: str | None = None, ee_link: str = "panda_hand_tcp") -> None:
        """Build the chain.

        Args:
            urdf_path: URDF to read; None = :func:`panda_urdf_path`.
            ee_link: the link whose pose is "the TCP" (ManiSkill's ``agent.tcp`` is
                ``panda_hand_tcp``).
        """
        import pytorch_kinematics as pk

        path = panda_urdf_path() if urdf_path is None else urdf_path
        if not os.path.isfile(path):
            raise FileNotFoundError(f"`urdf_path` {path!r} does not exist")
        with open(path, "rb") as f:
            urdf = f.read()
        # NOTE: the URDF parser writes a line to stderr for every attribute it does not know
        # (friction parameters); they are harmless, so we swallow them.
        with contextlib.redirect_stderr(io.StringIO()):
            chain = pk.build_serial_chain_from_urdf(urdf, ee_link)
        self.chain = chain.to(dtype=torch.float64)
        self.ee_link = ee_link
        self.joint_names: list[str] = list(self.chain.get_joint_parameter_names())
        if len(self.joint_names) != self.arm_dof:
            raise ValueError(f"expected a {self.arm_dof}-joint chain to {ee_link!r}, got {self.joint_names}")
        low, high = self.chain.get_joint_limits()
        self._low = torch.tensor(low, dtype=torch.float64)
        self._high = torch.tensor(high, dtype=torch.float64)

    # ----------------------------------------------------------------------------------------- #
    def _arm(self, qpos: Array) -> torch.Tensor:
        q = torch.as_tensor(qpos, dtype=torch.float64).detach().cpu()
        if q.shape[-1] not in (7, 9):
            raise ValueError(f"`qpos` must end in 7 or 9 joints, got shape {tuple(q.shape)}")
        return q[..., : self.arm_dof]

    @staticmethod
    def _out(x: torch.Tensor, ref: Array) -> Array:
        if _is_torch(ref):
            dtype = ref.dtype if ref.is_floating_point() else torch.get_default_dtype()
            return x.to(dtype=dtype, device=ref.device)
        return x.numpy()

    def _fk_matrix(self, q_arm: torch.Tensor) -> torch.Tensor:
        lead = q_arm.shape[:-1]
        m = self.chain.forward_kinematics(q_arm.reshape(-1, self.arm_dof)).get_matrix()
        return m.reshape(*lead, 4, 4)

    def _jacobian(self, q_arm: torch.Tensor) -> torch.Tensor:
        lead = q_arm.shape[:-1]
        j = self.chain.jacobian(q_arm.reshape(-1, self.arm_dof))
        return j.reshape(*lead, 6, self.arm_dof)

    def _step(self, q_arm: torch.Tensor, cmd: torch.Tensor, gain: float, scale: float):
        return torch.minimum(torch.maximum(q_arm + gain * scale * cmd, self._low), self._high)

    # ----------------------------------------------------------------------------------------- #
    def fk(self, qpos: Array) -> tuple[Array, Array]:
        """TCP pose in the robot base (root) frame.

        Args:
            qpos: (..., 7 or 9) float joint positions (ManiSkill's ``agent/qpos``; fingers ignored).

        Returns:
            ``(pos, quat)``: (..., 3) float positions in metres and (..., 4) float wxyz
            quaternions (sign as ``pytorch_kinematics`` gives it; q and -q are the same rotation).
        """
        import pytorch_kinematics as pk

        m = self._fk_matrix(self._arm(qpos))
        quat = pk.matrix_to_quaternion(m[..., :3, :3])
        return self._out(m[..., :3, 3], qpos), self._out(quat, qpos)

    def jacobian(self, qpos: Array) -> Array:
        """Geometric Jacobian of the TCP in the base frame.

        Args:
            qpos: (..., 7 or 9) float joint positions.

        Returns:
            (..., 6, 7) float; rows 0-2 map joint velocities to TCP linear velocity, rows 3-5 to
            angular velocity, both in the base frame.
        """
        return self._out(self._jacobian(self._arm(qpos)), qpos)

    def tcp_path_from_joint_deltas(
        self,
        qpos0: Array,
        actions: Array,
        base_pose: Array,
        *,
        gain: float = JOINT_DELTA_POS_GAIN,
        scale: float = 0.1,
    ) -> Array:
        """World TCP path that a ``pd_joint_delta_pos`` chunk is predicted to trace.

        Integrates ``q[t+1] = clamp(q[t] + gain * scale * clip(a[t, :7]))`` and maps every
        ``q[t]`` through FK and the base pose.

        Args:
            qpos0: (..., 7 or 9) float joint positions before the first action.
            actions: (..., H, 8) float normalised actions (arm dims first; the gripper is ignored).
            base_pose: (..., 7) float robot root pose in the world (position, wxyz quaternion).
            gain: realised fraction of each arm command per step (:data:`JOINT_DELTA_POS_GAIN`).
            scale: radians per unit command (0.1 for the Panda).

        Returns:
            (..., H+1, 3) float world TCP positions, the start first; type follows ``qpos0``.
        """
        q = self._arm(qpos0)
        a = torch.as_tensor(actions, dtype=torch.float64).detach().cpu()
        if a.shape[-1] < self.arm_dof:
            raise ValueError(f"`actions` must have >= 7 dims, got shape {tuple(a.shape)}")
        cmd = a[..., : self.arm_dof].clamp(-1.0, 1.0)
        lead = torch.broadcast_shapes(q.shape[:-1], cmd.shape[:-2])
        q = q.expand(*lead, self.arm_dof)
        qs = [q]
        for t in range(cmd.shape[-2]):
            q = self._step(q, cmd[..., t, :].expand(*lead, self.arm_dof), gain, scale)
            qs.append(q)
        pos = self._fk_matrix(torch.stack(qs, -2))[..., :3, 3]  # (..., H+1, 3) base frame
        pose = torch.as_tensor(base_pose, dtype=torch.float64).detach().cpu()
        world = _rotate(pose[..., None, 3:7], pos) + pose[..., None, :3]
        return self._out(world, qpos0)

    def displacement_to_joint_actions(
        self,
        qpos0: Array,
        displacement_world: Array,
        H: int,
        base_pose: Array,
        gripper_cmd: float | None = None,
        *,
        gain: float = JOINT_DELTA_POS_GAIN,
        scale: float = 0.1,
        damping: float = 0.05,
        hold_orientation: bool = True,
    ) -> tuple[Array, Array]:
        """Joint-delta chunk that moves the TCP by a world displacement over ``H`` steps.

        Damped-least-squares IK, closed over the joint-delta model:

        1. waypoint ``t`` is ``p0 + displacement * (t + 1) / H`` (base frame), orientation the
           start orientation when ``hold_orientation``;
        2. error ``e`` = waypoint minus FK of the modelled joints (position; plus the small-angle
           orientation error ``vee(R0 R^T - R R0^T) / 2``);
        3. ``dq = J^T (J J^T + damping^2 I)^-1 e`` (Buss & Kim 2005, Eq. 10);
        4. command ``clip(dq / (gain * scale), -1, 1)``, and the model advances by it.

        Args:
            qpos0: (..., 7 or 9) float joint positions now.
            displacement_world: (..., 3) float desired TCP displacement in metres, world frame.
            H: number of control steps, >= 1.
            base_pose: (..., 7) float robot root pose in the world.
            gripper_cmd: gripper command for every step, or None to leave it 0 and unmasked.
            gain: realised fraction of each arm command per step.
            scale: radians per unit command.
            damping: DLS damping (metres); larger is steadier near singularities, slower to track.
            hold_orientation: also keep the TCP orientation (6-row task); False uses 3 rows.

        Returns:
            ``(traj, mask)``: (..., H, 8) float32 actions and (..., H, 8) bool, True on the arm
            dims (and the gripper when ``gripper_cmd`` is given); type follows ``qpos0``.
        """
        if H < 1:
            raise ValueError(f"`H` must be >= 1, got {H}")
        q = self._arm(qpos0)
        disp = torch.as_tensor(displacement_world, dtype=torch.float64).detach().cpu()
        pose = torch.as_tensor(base_pose, dtype=torch.float64).detach().cpu()
        lead = torch.broadcast_shapes(q.shape[:-1], disp.shape[:-1], pose.shape[:-1])
        q = q.expand(*lead, self.arm_dof)
        disp_base = _rotate_inv(pose[..., 3:7], disp).expand(*lead, 3)
        m0 = self._fk_matrix(q)
        p0, r0 = m0[..., :3, 3], m0[..., :3, :3]
        rows = 6 if hold_orientation else 3
        eye = torch.eye(rows, dtype=torch.float64)
        cmds = []
        for t in range(H):
            m = self._fk_matrix(q)
            err = p0 + disp_base * (t + 1) / H - m[..., :3, 3]
            if hold_orientation:
                rel = r0 @ m[..., :3, :3].transpose(-1, -2)
                skew = 0.5 * (rel - rel.transpose(-1, -2))
                rot_err = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1)
                err = torch.cat([err, rot_err], -1)
            jac = self._jacobian(q)[..., :rows, :]
            jjt = jac @ jac.transpose(-1, -2) + damping**2 * eye
            dq = (jac.transpose(-1, -2) @ torch.linalg.solve(jjt, err[..., None]))[..., 0]
            cmd = (dq / (gain * scale)).clamp(-1.0, 1.0)
            q = self._step(q, cmd, gain, scale)
            cmds.append(cmd)
        traj = torch.zeros(*lead, H, self.arm_dof + 1, dtype=torch.float32)
        traj[..., : self.arm_dof] = torch.stack(cmds, -2).to(torch.float32)
        mask = torch.zeros(*lead, H, self.arm_dof + 1, dtype=torch.bool)
        mask[..., : self.arm_dof] = True
        if gripper_cmd is not None:
            traj[..., self.arm_dof] = gripper_cmd
            mask[..., self.arm_dof] = True
        if _is_torch(qpos0):
            return traj.to(qpos0.device), mask.to(qpos0.device)
        return traj.numpy(), mask.numpy()


# --------------------------------------------------------------------------------------------- #
# Chunk -> path decoding
# --------------------------------------------------------------------------------------------- #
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
            if _is_torch(chunks):
                return _as_like(path, chunks)
            return path.detach().cpu().numpy() if _is_torch(path) else path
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


# --------------------------------------------------------------------------------------------- #
# Calibration on a real env
# --------------------------------------------------------------------------------------------- #
def _make_env(env_id: str, control_mode: str):
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)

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
                gap = _rotate_inv(quat, goal - path[-1]) / scale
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
            cmds.append(scale * _rotate(quat, acts_arr[:, :3]))
            deltas.append(np.diff(path_arr, axis=0))
            paths.append(path_arr)
            acts_all.append(acts_arr)
            quats.append(quat)
    finally:
        env.close()
    c, d = np.concatenate(cmds), np.concatenate(deltas)
    gain = float((c * d).sum() / (c * c).sum())

    def predict(ep: int, s: int) -> np.ndarray:
        p = integrate_ee_delta_pos(
            paths[ep][s], acts_all[ep][s : s + window], gain=gain, scale=scale, base_quat_wxyz=quats[ep]
        )
        return p[-1]

    errs = _window_errors(paths, predict, window)
    return {
        "gain": gain,
        "cosine": float((c * d).sum() / np.linalg.norm(c) / np.linalg.norm(d)),
        "median_error_m": float(np.median(errs)),
        "max_error_m": float(errs.max()),
        "num_steps": int(len(c)),
        "env_id": env_id,
        "control_mode": control_mode,
    }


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
    c, d = np.concatenate(cmds), np.concatenate(deltas)
    gain = float((c * d).sum() / (c * c).sum())

    def predict(ep: int, s: int) -> np.ndarray:
        p = kin.tcp_path_from_joint_deltas(
            qposs[ep][s], acts_all[ep][s : s + window], bases[ep], gain=gain, scale=scale
        )
        return p[-1]

    errs = _window_errors(tcps, predict, window)
    return {
        "gain": gain,
        "cosine": float((c * d).sum() / np.linalg.norm(c) / np.linalg.norm(d)),
        "median_error_m": float(np.median(errs)),
        "max_error_m": float(errs.max()),
        "num_steps": int(len(c)),
        "env_id": env_id,
        "control_mode": "pd_joint_delta_pos",
    }
