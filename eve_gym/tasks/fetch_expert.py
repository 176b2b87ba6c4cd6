"""Scripted expert for the Fetch subtasks, acting in joint space (``pd_joint_delta_pos``, 13-D).

The arm follows TCP waypoints through damped-least-squares IK on Fetch's URDF
(:class:`eve_gym.robots.fetch_kinematics.FetchKinematics`, pytorch-kinematics), one clipped DLS step
(<= 0.1 rad, the controller's full delta) per env step; it ends by driving the arm joints back to
the rest keyframe in joint space, which is what MS-HAB's ``ee_rest`` and ``robot_rest`` require.
The base approaches by a simple rule before the arm moves: turn to face the target, then drive
until it is at the arm's working distance. Head and torso stay still (MS-HAB's stationary head).

It reads privileged state from the unwrapped env (object, handle and goal poses) and keeps a
phase per sub-env, so build one :class:`FetchExpert` per episode batch and call :meth:`reset`
after ``env.reset``.

Example (not run here: it builds a sim env)::

    env = gym.make("FetchPick-v1", obs_mode="state", sim_backend="cpu")
    obs, _ = env.reset(seed=0)
    expert = FetchExpert(env)
    for _ in range(200):
        obs, reward, term, trunc, info = env.step(expert.act())
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from eve_gym.robots.fetch_kinematics import FetchKinematics, chain_qpos
from eve_gym.tasks.fetch_home import ARM_QPOS_IDX, REST_QPOS

__all__ = ["FetchExpert"]

ARM_SCALE = 0.1  # rad per unit of the arm's normalized delta action
BASE_FORWARD_MAX, BASE_YAW_MAX = 1.0, 3.14  # the base controller's bounds (m/s, rad/s)
GRIP_OPEN, GRIP_CLOSED = 1.0, -1.0
_KIN: FetchKinematics | None = None


def _kin() -> FetchKinematics:
    global _KIN
    if _KIN is None:
        _KIN = FetchKinematics()
    return _KIN


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def _frame(x_axis: np.ndarray, y_hint: np.ndarray) -> np.ndarray:
    """Rotation whose x axis is ``x_axis`` and whose y axis is ``y_hint`` made orthogonal to it."""
    x = x_axis / np.linalg.norm(x_axis)
    y = y_hint - x * (x @ y_hint)
    y = y / np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], 1)


class FetchExpert:
    """Phase-machine expert for FetchPick/Place/Open/Close (see the module doc).

    Args:
        env: The env (wrapped or not); its control mode must be ``pd_joint_delta_pos``.
        working_distance: Base-to-target distance (m) the base approach aims at.
    """

    def __init__(self, env: Any, working_distance: float | None = None) -> None:
        base = env.unwrapped
        if base.control_mode != "pd_joint_delta_pos":
            raise ValueError(f"FetchExpert acts in pd_joint_delta_pos, got control_mode={base.control_mode!r}")
        self.env = base
        self.subtask = base.subtask
        default = {"pick": 0.6, "place": 0.6, "open": 0.72, "close": 0.52}[self.subtask]  # close: the open handle
        self.working_distance = default if working_distance is None else float(working_distance)
        self.kin = _kin()
        self.reset()

    def reset(self) -> None:
        """Starts every sub-env at its first phase."""
        b = self.env.num_envs
        self.phase = ["approach"] * b
        self.count = [0] * b
        self.anchor: list[np.ndarray | None] = [None] * b

    # ------------------------------------------------------------------ helpers
    def _to_root(self, p_world: np.ndarray, i: int) -> np.ndarray:
        root = self.env.agent.robot.pose
        m = _np(root.inv().to_transformation_matrix()[i if root.p.shape[0] > 1 else 0]).astype(np.float64)
        return m[:3, :3] @ p_world + m[:3, 3]

    def _arm_to(self, q: np.ndarray, pos: np.ndarray, rot: np.ndarray | None, gain: float = 2.0) -> np.ndarray:
        # the DLS step towards a point `gain` times as far (the PD lags the target), clipped to 0.1 rad
        tcp = self._tcp(q)[:3, 3]
        pos = tcp + gain * (np.asarray(pos) - tcp)
        dq = self.kin.arm_ik_step(chain_qpos(q), pos, rot, max_step=ARM_SCALE,
                                  rest=REST_QPOS[ARM_QPOS_IDX].astype(np.float64), rest_gain=0.2)
        return dq / ARM_SCALE

    def _arm_rest(self, q: np.ndarray) -> np.ndarray:
        return np.clip((REST_QPOS[ARM_QPOS_IDX] - q[ARM_QPOS_IDX]) / ARM_SCALE, -1, 1)

    def _tcp(self, q: np.ndarray) -> np.ndarray:
        return self.kin.fk_matrix(chain_qpos(q))

    def _base_approach(self, q: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, bool]:
        """(forward, yaw) normalized base action towards ``target`` (root-frame xy); done flag."""
        x, y, yaw = q[0], q[1], q[2]
        d = target[:2] - np.array([x, y])
        dist = float(np.linalg.norm(d))
        err_yaw = float(np.arctan2(d[1], d[0]) - yaw)
        err_yaw = (err_yaw + np.pi) % (2 * np.pi) - np.pi
        err_d = dist - self.working_distance
        done = abs(err_yaw) < 0.06 and abs(err_d) < 0.04
        yaw_rate = np.clip(4.0 * err_yaw, -1.5, 1.5)
        forward = np.clip(2.0 * err_d, -0.3, 0.3) if abs(err_yaw) < 0.15 else 0.0
        return np.array([forward / BASE_FORWARD_MAX, yaw_rate / BASE_YAW_MAX]), done

    # ------------------------------------------------------------------ act
    def act(self) -> torch.Tensor:
        """(B, 13) actions for the current state."""
        env = self.env
        qs = _np(env.agent.robot.get_qpos()).astype(np.float64)
        out = np.zeros((env.num_envs, 13), np.float32)
        for i in range(env.num_envs):
            out[i] = self._act_one(i, qs[i])
        return torch.as_tensor(out)

    def _act_one(self, i: int, q: np.ndarray) -> np.ndarray:
        a = self._act_arm_base(i, q)
        # hold head and torso at rest: the delta controller targets qpos + delta, so a zero action
        # lets the torso sag under the arm's weight (~0.5 mm per step)
        a[8:11] = np.clip((REST_QPOS[[4, 6, 3]] - q[[4, 6, 3]]) / ARM_SCALE, -1, 1)
        return a

    def _act_arm_base(self, i: int, q: np.ndarray) -> np.ndarray:
        env = self.env
        a = np.zeros(13, np.float64)
        a[7] = GRIP_CLOSED if self.subtask == "place" else GRIP_OPEN
        phase = self.phase[i]
        self.count[i] += 1
        if self.subtask in ("pick", "place"):
            tgt_world = _np(env.goal_site.pose.p[i] if self.subtask == "place" else env.cube.pose.p[i])
        else:
            tgt_world = _np(env.handle_pose.p[i])
        target = self._to_root(tgt_world.astype(np.float64), i)
        tcp = self._tcp(q)

        def go(new: str) -> None:
            self.phase[i], self.count[i] = new, 0

        if phase == "approach":
            a[11:13], done = self._base_approach(q, target)
            a[:7] = self._arm_rest(q)
            if done or self.count[i] > 25:
                go("pre")
            return np.clip(a, -1, 1)

        if self.subtask in ("pick", "place"):
            down = np.array([0.0, 0.0, -1.0])
            if self.subtask == "pick":
                cube_x = _np(env.cube.pose.to_transformation_matrix()[i, :3, 0]).astype(np.float64)
                yaw = q[2]
                fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
                # finger axis along the cube face nearest to the base's lateral axis
                lateral = np.cross([0, 0, 1.0], fwd)
                cands = [cube_x, np.cross([0, 0, 1.0], cube_x)]
                hint = max(cands, key=lambda v: abs(v @ lateral))
                hint = hint * np.sign(hint @ lateral)
            else:
                hint = np.cross([0, 0, 1.0], [np.cos(q[2]), np.sin(q[2]), 0.0])
            rot = _frame(down, hint)
            if self.subtask == "pick":
                above = target + np.array([0, 0, 0.12])
                if phase == "pre":
                    a[:7] = self._arm_to(q, above, rot)
                    if np.linalg.norm(tcp[:3, 3] - above) < 0.015 or self.count[i] > 50:
                        go("descend")
                elif phase == "descend":
                    a[:7] = self._arm_to(q, target + np.array([0, 0, 0.005]), rot)
                    if np.linalg.norm(tcp[:3, 3] - target) < 0.012 or self.count[i] > 30:
                        go("grasp")
                elif phase == "grasp":
                    a[:7] = self._arm_to(q, target, rot) * 0.3
                    a[7] = GRIP_CLOSED
                    if self.count[i] > 8:
                        self.anchor[i] = tcp[:3, 3] + np.array([0, 0, 0.15])
                        go("lift")
                elif phase == "lift":
                    a[7] = GRIP_CLOSED
                    a[:7] = self._arm_to(q, self.anchor[i], rot)
                    if tcp[2, 3] > self.anchor[i][2] - 0.02 or self.count[i] > 25:
                        go("rest")
                else:  # rest, hold
                    a[7] = GRIP_CLOSED
                    a[:7] = self._arm_rest(q)
                return np.clip(a, -1, 1)
            # place
            above = target + np.array([0, 0, 0.10])
            if phase == "pre":
                a[:7] = self._arm_to(q, above, rot)
                if np.linalg.norm(tcp[:3, 3] - above) < 0.03 or self.count[i] > 60:
                    go("lower")
            elif phase == "lower":
                a[:7] = self._arm_to(q, target + np.array([0, 0, 0.02]), rot)
                if tcp[2, 3] < target[2] + 0.03 or self.count[i] > 30:
                    go("release")
            elif phase == "release":
                a[7] = GRIP_OPEN
                if self.count[i] > 8:
                    self.anchor[i] = tcp[:3, 3] + np.array([0, 0, 0.12])
                    go("retreat")
            elif phase == "retreat":
                a[7] = GRIP_OPEN
                a[:7] = self._arm_to(q, self.anchor[i], rot)
                if tcp[2, 3] > self.anchor[i][2] - 0.02 or self.count[i] > 20:
                    go("rest")
            else:
                a[7] = GRIP_OPEN
                a[:7] = self._arm_rest(q)
            return np.clip(a, -1, 1)

        # open / close: grasp the fin handle from above (pointing down, as at rest, so the wrist
        # never flips), the fingers closing on its side faces
        open_dir = self._to_root(_np(env.open_direction[i]).astype(np.float64), i) - self._to_root(np.zeros(3), i)
        rot = _frame(np.array([0.0, 0.0, -1.0]), np.cross([0, 0, 1.0], -open_dir))  # fingers as at rest
        qd = float(_np(env.drawer_qpos[i]))
        qmin, qmax = (float(_np(v[i])) for v in env._qlimits())
        pre = target + np.array([0.0, 0.0, 0.1])
        if phase == "pre":
            a[:7] = self._arm_to(q, pre, rot)
            if np.linalg.norm(tcp[:3, 3] - pre) < 0.03 or self.count[i] > 35:
                go("reach")
        elif phase == "reach":
            a[:7] = self._arm_to(q, target - np.array([0.0, 0.0, 0.005]), rot)
            if np.linalg.norm(tcp[:3, 3] - target) < 0.012 or self.count[i] > 40:
                go("grasp")
        elif phase == "grasp":
            a[:7] = self._arm_to(q, target, rot) * 0.3
            a[7] = GRIP_CLOSED
            if self.count[i] > 5:
                go("move")
        elif phase == "move":
            a[7] = GRIP_CLOSED
            goal_q = qmax if self.subtask == "open" else qmin
            # aim past the joint limit (the limit stops the drawer), so the push does not fade
            step = np.clip(goal_q - qd, -0.04, 0.04) if self.subtask == "open" else -0.04
            a[:7] = self._arm_to(q, target + step * open_dir, rot)
            done = qd > qmin + 0.93 * (qmax - qmin) if self.subtask == "open" else qd < qmin + 0.003 * (qmax - qmin)
            if done or self.count[i] > 60:
                go("release")
        elif phase == "release":
            a[7] = GRIP_OPEN
            if self.count[i] > 6:
                # back off and up, so the joint-space return to rest clears the drawer
                self.anchor[i] = tcp[:3, 3] + 0.05 * open_dir + np.array([0, 0, 0.2])
                go("retreat")
        elif phase == "retreat":
            a[:7] = self._arm_to(q, self.anchor[i], rot)
            if np.linalg.norm(tcp[:3, 3] - self.anchor[i]) < 0.05 or self.count[i] > 20:
                go("rest")
        else:
            a[:7] = self._arm_rest(q)
        return np.clip(a, -1, 1)
