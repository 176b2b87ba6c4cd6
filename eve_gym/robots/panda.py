"""The Panda's kinematics (forward kinematics, Jacobians, joint-delta paths, DLS inverse) and its controllers'
calibrated gains (:data:`EE_DELTA_POS_GAIN`, :data:`JOINT_DELTA_POS_GAIN`).

``pd_joint_delta_pos``: arm command ``a`` in [-1, 1] asks for ``scale * a`` rad per joint
(``scale`` = 0.1) relative to the current joint positions; we model the realised joint step as
``gain * scale * a`` (:data:`JOINT_DELTA_POS_GAIN`, fitted by
:func:`eve_gym.robots.controller_gain.calibrate_joint_gain`) and map joints to the TCP with the
Panda URDF (:class:`PandaKinematics`). From rest the first step realises 0.25-0.34 of a joint
command instead of 0.39 (the arm's inertia), which a single gain cannot express.
Frames: positions are metres; quaternions are ``wxyz``; a pose is ``(7,)`` = position then quaternion.
"""

from __future__ import annotations

import contextlib
import io
import os

import torch

from eve_gym.ops.rotations import Array, is_torch, rotate, rotate_inv

__all__ = ["EE_DELTA_POS_GAIN", "JOINT_DELTA_POS_GAIN", "PandaKinematics", "panda_urdf_path"]

JOINT_DELTA_POS_GAIN: float = 0.39
"""Realised fraction of a ``pd_joint_delta_pos`` arm command per control step on the Panda
(PickCube-v1, CPU sim): ``calibrate_joint_gain(num_episodes=20, steps=40)`` gave 0.390 (seeds 0
and 100; cosine 0.996; 8-step TCP endpoint error median 5 mm); least squares over motion-planned
demos gave 0.393 (their 8-step TCP endpoints predicted to 2.5 mm median, 1 cm at worst). These
are the same PD drives as in the end-effector modes, hence the same ~0.39. From rest the first step
realises only 0.25-0.34 of its command and the third about 0.39 (the arm's inertia)."""

EE_DELTA_POS_GAIN: float = 0.39
"""Realised fraction of a ``pd_ee_delta_pos``/``pd_ee_delta_pose`` translation command per control
step on the Panda (PickCube-v1, CPU sim). ``calibrate_ee_gain(num_episodes=20, steps=40)`` gave
0.386 and 0.383 (seeds 0 and 100; cosine 0.99; 8-step endpoint error median 6 mm, max 2 cm);
least squares over motion-planned demos gave 0.391, and 8-step endpoints of those demos are
predicted to 2.7 mm median, 1 cm at worst. ``pd_ee_delta_pose`` gives the same value. It is
close to ``1 - exp(-dt * stiffness / damping) = 1 - exp(-0.05 * 1e3 / 1e2) = 0.393``,
the first-order response of the joint PD drives within one 50 ms control step. Recalibrate when
the robot, the controller gains or the control frequency change."""


def panda_urdf_path() -> str:
    """Path of ManiSkill's Panda URDF (``mani_skill/assets/robots/panda/panda_v2.urdf``).

    Example:
        >>> panda_urdf_path().endswith(os.path.join("robots", "panda", "panda_v2.urdf"))
        True
    """
    import mani_skill  # noqa: PLC0415  keeps mani_skill off the steering stack's import (eve_gym.stack, eve_gym.verifiers)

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
        import pytorch_kinematics as pk  # noqa: PLC0415  keeps pytorch_kinematics off the steering stack's import (eve_gym.stack, eve_gym.verifiers)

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
        if is_torch(ref):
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
        import pytorch_kinematics as pk  # noqa: PLC0415  keeps pytorch_kinematics off the steering stack's import (eve_gym.stack, eve_gym.verifiers)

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
        world = rotate(pose[..., None, 3:7], pos) + pose[..., None, :3]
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
        disp_base = rotate_inv(pose[..., 3:7], disp).expand(*lead, 3)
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
        if is_torch(qpos0):
            return traj.to(qpos0.device), mask.to(qpos0.device)
        return traj.numpy(), mask.numpy()
