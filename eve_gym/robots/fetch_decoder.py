"""Fetch joint-space candidates as TCP paths, and the Fetch primitives as action chunks (pure maths).

ManiSkill's Fetch ``pd_joint_delta_pos`` action is 13-D (``eve_gym.tasks.fetch_home``; the
controller order of ``mani_skill.agents.robots.fetch.Fetch``)::

    rows 0-6   arm joint deltas        (+-0.1 rad per unit; target = qpos + 0.1 a)
    row  7     gripper                 (absolute finger target, +1 open / -1 closed)
    rows 8-9   head pan, head tilt     (+-0.1 rad per unit; do not move the TCP)
    row  10    torso lift              (+-0.1 m per unit)
    rows 11-12 base forward velocity (+-1 m/s) and yaw rate (+-3.14 rad/s), ego-centric

:class:`FetchPathDecoder` runs a chunk through a per-channel model of these controllers from the
current qpos and maps every modelled configuration through Fetch's FK
(:class:`~eve_gym.robots.fetch_kinematics.FetchKinematics`, whose chain includes the base's x, y, yaw
root joints and the torso), then to the world with the robot's root pose. The model
(:class:`FetchGains`, measured by ``research/fetch_gain_probe.py``, FetchPick-v1, CPU, seed 1, 8
steps of a constant command from a still robot):

- arm: each step realises ``arm`` = 0.37 of its commanded delta (cumulative fractions 0.26, 0.32,
  0.34, 0.36, 0.36, 0.37, 0.37, 0.38 over steps 1-8; the delta is relative to the measured qpos,
  so the PD's lag never catches up, as on the Panda's 0.39);
- torso: ``torso`` = 0.2 (cumulative 0.05 ... 0.21 after 8 steps; the torso is heavy);
- base: a first-order lag on the velocity targets, ``v <- v_cmd + lag (v - v_cmd)`` per step
  from rest (forward ``forward_lag`` 0.72: cumulative 0.19 ... 0.71 of the commanded distance after
  8 steps, modelled 0.28 ... 0.71; yaw ``yaw_lag`` 0.1: 0.89 ... 0.98, modelled 0.90 ... 0.99).

:data:`COMMANDED` (gains 1, no lag) decodes the commanded targets instead: the TCP path if every
step reached its target, which is what the controller is asked for.

:class:`FetchPrimitiveMapper` is the Primitive verifier's mapper for Fetch: a cartesian nudge of
the TCP becomes arm joint deltas by damped least squares on the arm's Jacobian columns (closed over
the arm model above, orientation held), and the mobile primitives (:data:`MOBILE_PRIMITIVES`:
base forward / back, turn left / right, torso up / down) set the base-velocity or torso row only.

Example:
    >>> import numpy as np
    >>> from eve_gym.tasks.fetch_home import REST_QPOS
    >>> decode = FetchPathDecoder()
    >>> chunks = np.zeros((2, 4, 13), np.float32); chunks[1, :, 11] = 1.0  # candidate 1 drives forward
    >>> paths = decode(chunks, np.zeros(7), REST_QPOS, np.r_[0, 0, 0, 1, 0, 0, 0])
    >>> paths.shape, bool(np.allclose(paths[0], paths[0, :1])), bool(paths[1, -1, 0] > paths[1, 0, 0] + 0.05)
    ((2, 5, 3), True, True)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from eve_gym.robots.fetch_kinematics import ARM_SLICE, FetchKinematics, chain_qpos, dls_step, rotation_error

__all__ = [
    "ACTION_DIM",
    "ARM_ROWS",
    "BASE_FORWARD_ROW",
    "BASE_YAW_ROW",
    "CALIBRATED",
    "COMMANDED",
    "GRIPPER_ROW",
    "MOBILE_PRIMITIVES",
    "TORSO_ROW",
    "FetchGains",
    "FetchPathDecoder",
    "FetchPrimitiveMapper",
    "fetch_context_parts",
    "integrate_chain",
    "is_fetch",
]

ACTION_DIM = 13
ARM_ROWS = slice(0, 7)
GRIPPER_ROW = 7
TORSO_ROW = 10
BASE_FORWARD_ROW, BASE_YAW_ROW = 11, 12
JOINT_SCALE = 0.1  # rad (arm, head) or m (torso) per unit command
BASE_FORWARD_MAX, BASE_YAW_MAX = 1.0, 3.14  # the base controller's bounds (m/s, rad/s)
CONTROL_DT = 0.05  # ManiSkill's default 20 Hz control
_TORSO = 3  # the torso's index in the 11-joint chain (base x, y, yaw, torso, arm 7)


@dataclass(frozen=True)
class FetchGains:
    """The per-channel model of Fetch's ``pd_joint_delta_pos`` (see the module doc).

    Attributes:
        arm: realised fraction of an arm delta per step.
        torso: realised fraction of a torso delta per step.
        forward_lag: per-step lag of the base's forward velocity (0 = reaches its target at once).
        yaw_lag: per-step lag of the base's yaw rate.
    """

    arm: float = 0.37
    torso: float = 0.2
    forward_lag: float = 0.72
    yaw_lag: float = 0.1

    def __post_init__(self) -> None:
        for name in ("arm", "torso"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"`{name}` gain must be in (0, 1], got {getattr(self, name)!r}")
        for name in ("forward_lag", "yaw_lag"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"`{name}` must be in [0, 1), got {getattr(self, name)!r}")


CALIBRATED = FetchGains()
"""The measured model (``research/fetch_gain_probe.py``)."""
COMMANDED = FetchGains(arm=1.0, torso=1.0, forward_lag=0.0, yaw_lag=0.0)
"""Every step reaches its target: decodes the commanded targets."""


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def integrate_chain(q11: np.ndarray, actions: np.ndarray, kin: FetchKinematics, gains: FetchGains = CALIBRATED,
                    dt: float = CONTROL_DT) -> np.ndarray:
    """(..., H+1, 11) modelled chain joints (base x, y, yaw, torso, arm 7) of 13-D action chunks.

    Args:
        q11: (11,) chain joints now (:func:`~eve_gym.robots.fetch_kinematics.chain_qpos`).
        actions: (..., H, 13) normalised actions (clipped to [-1, 1], as the env does).
        kin: supplies the torso and arm limits.
        gains: the controller model.
        dt: control period (s).
    """
    a = np.clip(np.asarray(actions, np.float64), -1.0, 1.0)
    if a.shape[-1] != ACTION_DIM:
        raise ValueError(f"Fetch `actions` must end in {ACTION_DIM} dims, got shape {a.shape}")
    lead = a.shape[:-2]
    q = np.broadcast_to(np.asarray(q11, np.float64), (*lead, 11)).copy()
    low, high = kin.arm_low_high
    t_low, t_high = kin.low[_TORSO], kin.high[_TORSO]
    v = np.zeros(lead)
    w = np.zeros(lead)
    out = [q.copy()]
    for t in range(a.shape[-2]):
        row = a[..., t, :]
        yaw = q[..., 2].copy()
        v_cmd, w_cmd = BASE_FORWARD_MAX * row[..., BASE_FORWARD_ROW], BASE_YAW_MAX * row[..., BASE_YAW_ROW]
        v = v_cmd + gains.forward_lag * (v - v_cmd)
        w = w_cmd + gains.yaw_lag * (w - w_cmd)
        q[..., 0] += v * np.cos(yaw) * dt
        q[..., 1] += v * np.sin(yaw) * dt
        q[..., 2] += w * dt
        q[..., _TORSO] = np.clip(q[..., _TORSO] + gains.torso * JOINT_SCALE * row[..., TORSO_ROW], t_low, t_high)
        q[..., ARM_SLICE] = np.clip(q[..., ARM_SLICE] + gains.arm * JOINT_SCALE * row[..., ARM_ROWS], low, high)
        out.append(q.copy())
    return np.stack(out, -2)


class FetchPathDecoder:
    """``decode(chunks, tcp_pose, qpos, base_pose) -> (..., N, H+1, 3)`` world TCP paths on Fetch.

    The signature of :class:`eve_gym.robots.path_decoder.PathDecoder`: ``qpos`` is ManiSkill's 15-joint
    Fetch qpos, ``base_pose`` the robot's root pose (``agent.robot.pose``; the base's own motion is in
    the qpos), ``tcp_pose`` is unused (FK gives the start). ``gripper_index`` tells the verifier
    input which row is the gripper (policies trained by ``eve-train`` record -1, which on Fetch is
    the base's yaw rate).
    """

    control_mode = "pd_joint_delta_pos"
    gripper_index = GRIPPER_ROW

    def __init__(self, gains: FetchGains = CALIBRATED, kinematics: FetchKinematics | None = None) -> None:
        self.gains = gains
        self.kinematics = kinematics or FetchKinematics()

    def chain(self, chunks: Any, qpos: Any) -> np.ndarray:
        """(..., N, H+1, 11) modelled chain joints."""
        return integrate_chain(chain_qpos(np.asarray(qpos, np.float64)), _np(chunks), self.kinematics, self.gains)

    def __call__(self, chunks: Any, tcp_pose: Any, qpos: Any, base_pose: Any) -> np.ndarray:
        qs = self.chain(chunks, qpos)
        pos = self.kinematics.fk_matrix(qs)[..., :3, 3]
        root = np.asarray(_np(base_pose), np.float64)
        return pos @ _quat_matrix(root[3:7]).T + root[:3]


# ---------------------------------------------------------------------- primitives
MOBILE_PRIMITIVES: dict[str, tuple[int, float, str]] = {
    "Base Forward": (BASE_FORWARD_ROW, 1.0, "drive the robot's base a little forward"),
    "Base Back": (BASE_FORWARD_ROW, -1.0, "drive the robot's base a little backward"),
    "Turn Left": (BASE_YAW_ROW, 1.0, "turn the robot's base a little to the left (counter-clockwise from above)"),
    "Turn Right": (BASE_YAW_ROW, -1.0, "turn the robot's base a little to the right (clockwise from above)"),
    "Torso Up": (TORSO_ROW, 1.0, "raise the robot's torso a little"),
    "Torso Down": (TORSO_ROW, -1.0, "lower the robot's torso a little"),
}
"""Fetch's mobile primitives: name -> (action row, sign, description). Each sets its one row."""
MOBILE_MAGNITUDE = {BASE_FORWARD_ROW: 0.05, BASE_YAW_ROW: 0.1, TORSO_ROW: 0.05}
"""What one primitive is meant to move over the executed rows: base 5 cm, yaw 0.1 rad (~5 cm at the
TCP's ~0.5 m reach), torso 5 cm (the arm nudges are 5 cm)."""


def _mobile_command(row: int, n: int, gains: FetchGains, dt: float = CONTROL_DT) -> float:
    """The normalised command that the model says moves ``row`` by its magnitude in ``n`` steps."""
    if row == TORSO_ROW:
        per_unit = n * gains.torso * JOINT_SCALE
    else:
        lag, vmax = (gains.forward_lag, BASE_FORWARD_MAX) if row == BASE_FORWARD_ROW else (gains.yaw_lag, BASE_YAW_MAX)
        per_unit = vmax * dt * sum(1 - lag**k for k in range(1, n + 1))
    return float(min(1.0, MOBILE_MAGNITUDE[row] / per_unit))


class FetchPrimitiveMapper:
    """The Primitive verifier's mapper on Fetch, built at one state (``qpos``, root ``base_pose``).

    ``mapper(displacement_world, gripper_cmd, H) -> (traj, mask)``: (H, 13) float32 and bool, the
    executed rows ``[action_offset, action_offset + n_action_steps)`` filled, other rows masked
    out; arm rows 0-6 from DLS IK (orientation held), the gripper row 7 only when ``gripper_cmd``
    is given. ``mapper.mobile(name, H)`` does the same for a :data:`MOBILE_PRIMITIVES` name, setting
    only its row; ``mapper.mobile_displacements(H)`` is the world TCP displacement each is predicted
    to cause (the decoder's model), for the oracle.
    """

    mobile_primitives = tuple(MOBILE_PRIMITIVES)

    def __init__(self, qpos: Any, base_pose: Any, *, action_offset: int, n_action_steps: int,
                 action_dim: int = ACTION_DIM, kinematics: FetchKinematics | None = None,
                 gains: FetchGains = CALIBRATED, damping: float = 0.05, rot_weight: float = 0.3) -> None:
        if action_dim != ACTION_DIM:
            raise ValueError(f"Fetch's pd_joint_delta_pos has {ACTION_DIM} action dims, the policy has {action_dim}")
        if n_action_steps < 1:
            raise ValueError(f"`n_action_steps` must be >= 1, got {n_action_steps}")
        self.qpos = np.asarray(_np(qpos), np.float64)
        self.q11 = chain_qpos(self.qpos)
        root = np.asarray(_np(base_pose), np.float64)
        self.root_rot, self.root_pos = _quat_matrix(root[3:7]), root[:3]
        self.off, self.n = int(action_offset), int(n_action_steps)
        self.kin = kinematics or FetchKinematics()
        self.gains, self.damping, self.rot_weight = gains, float(damping), float(rot_weight)

    def _rows(self, h: int) -> slice:
        if self.off + self.n > h:
            raise ValueError(f"chunk of {h} rows is shorter than action_offset + n_action_steps = {self.off + self.n}")
        return slice(self.off, self.off + self.n)

    def arm_commands(self, displacement_world: Any) -> np.ndarray:
        """(n_action_steps, 7) arm commands that move the TCP by the world displacement, orientation held."""
        disp = self.root_rot.T @ np.asarray(displacement_world, np.float64).reshape(3)
        q = self.q11.copy()
        m0 = self.kin.fk_matrix(q)
        p0, r0 = m0[:3, 3], m0[:3, :3]
        low, high = self.kin.arm_low_high
        step = self.gains.arm * JOINT_SCALE
        cmds = []
        for t in range(self.n):
            m = self.kin.fk_matrix(q)
            jac = self.kin.jacobian(q)[:, ARM_SLICE]
            err = np.concatenate([p0 + disp * (t + 1) / self.n - m[:3, 3],
                                  self.rot_weight * rotation_error(m[:3, :3], r0)])
            j = np.concatenate([jac[:3], self.rot_weight * jac[3:]])
            cmd = np.clip(dls_step(j, err, damping=self.damping) / step, -1.0, 1.0)
            q[ARM_SLICE] = np.clip(q[ARM_SLICE] + step * cmd, low, high)
            cmds.append(cmd)
        return np.stack(cmds)

    def __call__(self, displacement_world: Any, gripper_cmd: float | None, h: int) -> tuple[np.ndarray, np.ndarray]:
        rows = self._rows(h)
        traj = np.zeros((h, ACTION_DIM), np.float32)
        mask = np.zeros((h, ACTION_DIM), bool)
        traj[rows, ARM_ROWS] = self.arm_commands(displacement_world)
        mask[rows, ARM_ROWS] = True
        if gripper_cmd is not None:
            traj[rows, GRIPPER_ROW] = float(gripper_cmd)
            mask[rows, GRIPPER_ROW] = True
        return traj, mask

    def mobile(self, name: str, h: int) -> tuple[np.ndarray, np.ndarray]:
        """(H, 13) chunk and mask of a mobile primitive: its one row, on the executed rows."""
        if name not in MOBILE_PRIMITIVES:
            raise ValueError(f"unknown mobile primitive {name!r}; expected one of {list(MOBILE_PRIMITIVES)}")
        row, sign, _ = MOBILE_PRIMITIVES[name]
        rows = self._rows(h)
        traj = np.zeros((h, ACTION_DIM), np.float32)
        mask = np.zeros((h, ACTION_DIM), bool)
        traj[rows, row] = sign * _mobile_command(row, self.n, self.gains)
        mask[rows, row] = True
        return traj, mask

    def mobile_displacements(self, h: int) -> dict[str, np.ndarray]:
        """name -> (3,) world TCP displacement the model predicts for each mobile primitive."""
        chunks = np.stack([self.mobile(name, h)[0][self._rows(h)] for name in MOBILE_PRIMITIVES])
        qs = integrate_chain(self.q11, chunks, self.kin, self.gains)
        pos = self.kin.fk_matrix(qs[:, [0, -1]])[..., :3, 3] @ self.root_rot.T
        return {name: pos[i, 1] - pos[i, 0] for i, name in enumerate(MOBILE_PRIMITIVES)}


def is_fetch(task: Any, policy: Any = None) -> bool:
    """The task runs ManiSkill's Fetch (its adapter builds the env with ``robot_uids="fetch"``)."""
    return (getattr(task, "env_kwargs", None) or {}).get("robot_uids") == "fetch"


def fetch_context_parts(policy: Any) -> tuple[FetchPathDecoder, Any]:
    """The verifier input's decoder and primitive-mapper factory for a Fetch policy.

    Raises:
        ValueError: the policy does not act in Fetch's 13-D ``pd_joint_delta_pos``.
    """
    meta = policy.metadata
    if meta.control_mode != "pd_joint_delta_pos" or meta.action_dim != ACTION_DIM:
        raise ValueError(f"Fetch verifiers decode pd_joint_delta_pos with {ACTION_DIM} action dims; the policy has "
                         f"control_mode={meta.control_mode!r}, action_dim={meta.action_dim}")
    kin = FetchKinematics()
    decoder = FetchPathDecoder(kinematics=kin)

    def factory(qpos: np.ndarray, base_pose: np.ndarray) -> FetchPrimitiveMapper:
        return FetchPrimitiveMapper(qpos, base_pose, action_offset=meta.action_offset,
                                    n_action_steps=meta.n_action_steps, kinematics=kin)

    return decoder, factory


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)
