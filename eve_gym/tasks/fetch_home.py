"""MS-HAB-style Fetch subtasks in a small home scene built from primitive shapes (no download).

Scene (world frame; the robot's root stays at the origin and its base moves through the three
root joints, as in ManiSkill's Fetch): a kitchen counter in front (+x), top at 0.75 m; a box
cabinet with one drawer standing on the counter to the robot's right (-y); a cube on the
counter; a side table (the second surface, top at 0.45 m) to the left (+y) for Place.

Subtasks (``max_episode_steps`` 200, MS-HAB's horizon):

* ``FetchPick-v1``: pick the cube up and return to the rest pose.
* ``FetchPlace-v1``: the cube starts in the closed gripper (at the rest pose, lifted over the
  counter); place it within 0.15 m of a goal on the side table and return to rest.
* ``FetchOpen-v1`` / ``FetchClose-v1``: open the shut / close the open drawer, return to rest.

Success (MS-HAB's ``sequential_task.py`` checks; REFERENCE-NOTES §2.2): the subtask's condition
AND ``ee_rest`` (the TCP within 0.05 m of the rest TCP position, carried with the current base
pose) AND ``robot_rest`` (torso and arm joints within 0.6 rad of the rest keyframe when the
subtask ends holding the object, 0.2 rad otherwise) AND ``is_static`` (Fetch's ``is_static(0.2,
0.05)``). The cumulative-force limit is not part of ``success`` here; the labeler applies it
(``EventSignals`` + ``label_episode``), see docs/fetch.md.

Spawn (MS-HAB style): the base faces its target from a standoff, with U(-0.1, 0.1) m noise on x
and y and U(-0.3, 0.3) rad on yaw; the arm starts at the rest keyframe plus N(0, 0.2) rad noise
(MS-HAB's ``robot_init_qpos_noise``), clipped to the joint limits; the cube gets U(-0.05, 0.05) m
on x / y and a random yaw; the cabinet U(-0.03, 0.03) m along y. All draws use ManiSkill's
``_batched_episode_rng``, so a seed fixes the episode on either backend.

Observations (``obs_mode="state"``): ManiSkill's agent state (qpos, qvel of all 15 joints) then
``tcp_pose_wrt_base``, ``obj_pose_wrt_base`` (the cube, or the drawer handle),
``goal_pos_wrt_base`` (Place), ``is_grasped``. Cameras ``fetch_head`` and ``fetch_hand`` come
with the agent (128 x 128). Control: ``pd_joint_delta_pos`` (default), 13-D: arm 0-6 (+-0.1
rad), gripper 7, body 8-10 (head pan, head tilt, torso), base 11-12 (forward and yaw velocity).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.agents.robots.fetch.fetch import FETCH_BASE_COLLISION_BIT, FETCH_WHEELS_COLLISION_BIT, Fetch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building.ground import build_ground
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Pose

from eve_gym.robots.fetch_kinematics import FetchKinematics, chain_qpos
from eve_gym.tasks.drawer import (
    DRAWER_DAMPING,
    HANDLE_GRASP_LOCAL,
    DrawerQuantities,
    build_drawer_cabinet,
)

__all__ = [
    "ARM_QPOS_IDX",
    "COUNTER_TOP",
    "FetchCloseEnv",
    "FetchHomeEnv",
    "FetchOpenEnv",
    "FetchPickEnv",
    "FetchPlaceEnv",
    "REST_QPOS",
]

REST_QPOS = np.array(
    [0, 0, 0, 0.386, 0, -0.370, 0.562, -1.032, 0.695, 0.955, -0.1, 2.077, 0, 0.015, 0.015], np.float32
)
"""Fetch's ``rest`` keyframe (ManiSkill's qpos order), MS-HAB's resting pose."""
ARM_QPOS_IDX = [5, 7, 8, 9, 10, 11, 12]
"""Positions of the 7 arm joints in ManiSkill's Fetch qpos."""
REST_CHECK_IDX = [3, 5, 7, 8, 9, 10, 11, 12]
"""Torso and arm joints (MS-HAB's ``qpos[3:-2]`` less the head, which its wrapper holds still)."""

COUNTER_CENTER, COUNTER_HALF = (1.0, 0.0), (0.3, 0.9, 0.375)
COUNTER_TOP = 2 * COUNTER_HALF[2]
SIDE_TABLE_CENTER, SIDE_TABLE_HALF = (0.0, 1.2), (0.3, 0.3, 0.225)
CUBE_HALF = 0.025
CUBE_XY = (0.82, 0.0)
CABINET_XY = (0.86, -0.55)  # the cabinet's centre; its front (the drawer) faces -x
PICK_STANDOFF = 0.6  # base-to-object distance at spawn (the rest TCP is ~0.5 m ahead)
DRAWER_STANDOFF = 0.75
BASE_XY_NOISE, BASE_YAW_NOISE, ARM_QPOS_NOISE = 0.1, 0.3, 0.2


def _box_actor(scene: Any, name: str, centre: tuple[float, float, float], half: tuple[float, ...],
               color: list[float], *, static: bool = True) -> Any:
    builder = scene.create_actor_builder()
    builder.add_box_collision(half_size=list(half))
    builder.add_box_visual(half_size=list(half), material=sapien.render.RenderMaterial(base_color=color))
    builder.initial_pose = sapien.Pose(p=list(centre))
    return builder.build_static(name=name) if static else builder.build(name=name)


def _yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    half = yaw / 2
    zero = torch.zeros_like(half)
    return torch.stack([half.cos(), zero, zero, half.sin()], -1)


class FetchHomeEnv(DrawerQuantities, BaseEnv):
    """The shared scene and spawn of the Fetch subtasks; subclasses set the target and success.

    Attributes set by subclasses: ``subtask`` ("pick", "place", "open", "close").
    """

    SUPPORTED_ROBOTS = ["fetch"]
    agent: Fetch
    subtask: str = "pick"
    ee_rest_thresh = 0.05  # MS-HAB's ee_rest_thresh
    rest_tol, rest_tol_grasping = 0.2, 0.6  # MS-HAB's robot_resting_qpos_tolerance(_grasping)
    open_frac, closed_frac = 0.9, 0.01
    goal_thresh = 0.15  # MS-HAB's obj_goal_thresh (sphere goal)

    def __init__(self, *args: Any, robot_uids: str = "fetch", robot_init_qpos_noise: float = ARM_QPOS_NOISE,
                 base_xy_noise: float = BASE_XY_NOISE, base_yaw_noise: float = BASE_YAW_NOISE,
                 drawer_damping_scale: float = 1.0,
                 **kwargs: Any) -> None:
        for name, value in (("robot_init_qpos_noise", robot_init_qpos_noise), ("base_xy_noise", base_xy_noise),
                            ("base_yaw_noise", base_yaw_noise), ("drawer_damping_scale", drawer_damping_scale)):
            if not float(value) >= 0:
                raise ValueError(f"`{name}` must be >= 0, got {value!r}")
        self.robot_init_qpos_noise = float(robot_init_qpos_noise)
        self.base_xy_noise, self.base_yaw_noise = float(base_xy_noise), float(base_yaw_noise)
        self.drawer_damping = DRAWER_DAMPING * float(drawer_damping_scale)
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ------------------------------------------------------------------ scene
    @property
    def _default_sensor_configs(self) -> list[CameraConfig]:
        return []  # the fetch_head and fetch_hand cameras come with the agent

    @property
    def _default_human_render_camera_configs(self) -> CameraConfig:
        pose = sapien_utils.look_at([-0.9, 1.3, 1.8], [0.6, -0.1, 0.7])
        return CameraConfig("render_camera", pose=pose, width=512, height=512, fov=1.2, near=0.01, far=100)

    def _load_agent(self, options: dict) -> None:
        super()._load_agent(options, sapien.Pose())

    def _load_scene(self, options: dict) -> None:
        self.ground = build_ground(self.scene)
        self.counter = _box_actor(self.scene, "counter", (*COUNTER_CENTER, COUNTER_HALF[2]), COUNTER_HALF,
                                  [0.75, 0.72, 0.68, 1])
        self.side_table = _box_actor(self.scene, "side_table", (*SIDE_TABLE_CENTER, SIDE_TABLE_HALF[2]),
                                     SIDE_TABLE_HALF, [0.45, 0.3, 0.2, 1])
        self.cube = _box_actor(self.scene, "cube", (*CUBE_XY, COUNTER_TOP + CUBE_HALF), (CUBE_HALF,) * 3,
                               [0.85, 0.1, 0.1, 1], static=False)
        self.cabinet = build_drawer_cabinet(self.scene, damping=self.drawer_damping)
        self.drawer = self.cabinet.links_map["drawer"]
        self.drawer_joint = self.cabinet.joints_map["drawer_joint"]
        builder = self.scene.create_actor_builder()
        builder.add_sphere_visual(radius=0.02, material=sapien.render.RenderMaterial(base_color=[0, 1, 0, 1]))
        builder.initial_pose = sapien.Pose(p=[*SIDE_TABLE_CENTER, 2 * SIDE_TABLE_HALF[2] + CUBE_HALF])
        self.goal_site = builder.build_kinematic(name="goal_site")
        self._hidden_objects.append(self.goal_site)
        # as ReplicaCAD's scene builder does: the wheels collide with nothing in the scene and the
        # base not with the floor (the base moves on its root joints; a floor contact would count
        # hundreds of newtons per step into MS-HAB's robot_force)
        for actor in (self.ground, self.counter, self.side_table, *self.cabinet.links):
            actor.set_collision_group_bit(group=2, bit_idx=FETCH_WHEELS_COLLISION_BIT, bit=1)
        self.ground.set_collision_group_bit(group=2, bit_idx=FETCH_BASE_COLLISION_BIT, bit=1)

    # ------------------------------------------------------------------ episodes
    def _spawn_target_xy(self, b: int) -> torch.Tensor:
        """(b, 2) world xy the base faces at spawn."""
        raise NotImplementedError

    standoff = PICK_STANDOFF

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        with torch.device(self.device):
            b = len(env_idx)
            rng = self._batched_episode_rng[env_idx]
            # cabinet along y, cube xy + yaw
            cab = torch.zeros((b, 3))
            cab[:, 0] = CABINET_XY[0]
            cab[:, 1] = CABINET_XY[1] + torch.as_tensor(rng.uniform(-0.03, 0.03), dtype=torch.float32)
            cab[:, 2] = COUNTER_TOP
            self.cabinet.set_pose(Pose.create_from_pq(p=cab))
            self._cab_xy = cab[:, :2]
            qmin, qmax = self._qlimits()
            start = qmax[env_idx] if self.subtask == "close" else qmin[env_idx]
            self.cabinet.set_qpos(start[:, None])
            self.cabinet.set_qvel(torch.zeros((b, 1)))
            cube = torch.zeros((b, 3))
            cube[:, 0] = CUBE_XY[0] + torch.as_tensor(rng.uniform(-0.05, 0.05), dtype=torch.float32)
            cube[:, 1] = CUBE_XY[1] + torch.as_tensor(rng.uniform(-0.05, 0.05), dtype=torch.float32)
            cube[:, 2] = COUNTER_TOP + CUBE_HALF
            cube_yaw = torch.as_tensor(rng.uniform(-np.pi / 4, np.pi / 4), dtype=torch.float32)
            self.cube.set_pose(Pose.create_from_pq(p=cube, q=_yaw_quat(cube_yaw)))
            goal = torch.zeros((b, 3))
            goal[:, 0] = SIDE_TABLE_CENTER[0] + torch.as_tensor(rng.uniform(-0.1, 0.1), dtype=torch.float32)
            goal[:, 1] = SIDE_TABLE_CENTER[1] + torch.as_tensor(rng.uniform(-0.1, 0.1), dtype=torch.float32)
            goal[:, 2] = 2 * SIDE_TABLE_HALF[2] + CUBE_HALF
            self.goal_site.set_pose(Pose.create_from_pq(p=goal))

            # base: face the target from the standoff, plus noise; arm: rest + noise
            target = self._spawn_target_xy(env_idx)
            nx = self.base_xy_noise
            noise = torch.as_tensor(np.stack([rng.uniform(-nx, nx), rng.uniform(-nx, nx)], 1), dtype=torch.float32)
            yaw_noise = torch.as_tensor(rng.uniform(-self.base_yaw_noise, self.base_yaw_noise), dtype=torch.float32)
            facing = self._facing(target)
            base_xy = target - self.standoff * torch.stack([facing.cos(), facing.sin()], 1) + noise
            qpos = torch.as_tensor(REST_QPOS).repeat(b, 1)
            qpos[:, 0:2] = base_xy
            qpos[:, 2] = facing + yaw_noise
            arm_noise = torch.as_tensor(rng.normal(0, 1, (7,)), dtype=torch.float32).reshape(b, 7)
            qpos[:, ARM_QPOS_IDX] += self.robot_init_qpos_noise * arm_noise
            low, high = self.agent.robot.get_qlimits()[0].T.to(qpos.device)
            qpos = torch.minimum(torch.maximum(qpos, low), high)
            self.agent.reset(qpos)
            self._after_spawn(env_idx)

    def _facing(self, target: torch.Tensor) -> torch.Tensor:
        """(b,) yaw of the base at spawn (the direction it faces)."""
        return torch.zeros(target.shape[0])  # the counter is ahead (+x)

    def _after_spawn(self, env_idx: torch.Tensor) -> None:
        """Hook after the robot is placed (Place puts the cube in the gripper)."""

    # ------------------------------------------------------------------ quantities
    @property
    def base_pose(self) -> Pose:
        """(B,) world pose of the mobile base (root pose times the base joints x, y, yaw)."""
        q = self.agent.robot.get_qpos()
        p = torch.zeros((q.shape[0], 3), device=self.device)
        p[:, :2] = q[:, :2]
        return self.agent.robot.pose * Pose.create_from_pq(p=p, q=_yaw_quat(q[:, 2]))

    @property
    def ee_rest_world_pos(self) -> torch.Tensor:
        """(B, 3) where the TCP would be at the rest keyframe with the base where it is now."""
        if not hasattr(self, "_ee_rest_local"):
            pos, _ = FetchKinematics().fk(chain_qpos(REST_QPOS.astype(np.float64)))
            self._ee_rest_local = torch.as_tensor(pos, dtype=torch.float32, device=self.device)
        base = self.base_pose
        return (base * Pose.create_from_pq(p=self._ee_rest_local.expand(base.p.shape[0], 3))).p

    def target_actor(self) -> Any:
        """The actor or link the subtask manipulates (the cube or the drawer)."""
        return self.drawer if self.subtask in ("open", "close") else self.cube

    def target_pose(self) -> Pose:
        return self.handle_pose if self.subtask in ("open", "close") else self.cube.pose

    # ------------------------------------------------------------------ evaluate / obs
    def evaluate(self) -> dict[str, torch.Tensor]:
        is_grasped = self.agent.is_grasping(self.target_actor(), max_angle=30)
        tcp = self.agent.tcp.pose.p
        ee_rest = torch.linalg.norm(tcp - self.ee_rest_world_pos, dim=1) <= self.ee_rest_thresh
        qpos = self.agent.robot.get_qpos()
        dist = (qpos[:, REST_CHECK_IDX] - torch.as_tensor(REST_QPOS[REST_CHECK_IDX], device=self.device)).abs()
        holding = self.subtask == "pick"
        robot_rest = (dist < (self.rest_tol_grasping if holding else self.rest_tol)).all(dim=1)
        is_static = self.agent.is_static(threshold=0.2, base_threshold=0.05)
        out = {"is_grasped": is_grasped, "ee_rest": ee_rest, "robot_rest": robot_rest, "is_static": is_static}
        qmin, qmax = self._qlimits()
        q = self.drawer_qpos
        out.update(
            articulation_open=q > qmin + self.open_frac * (qmax - qmin),
            articulation_closed=q < qmin + self.closed_frac * (qmax - qmin),
            handle_active_joint_qpos=q, handle_active_joint_qmin=qmin, handle_active_joint_qmax=qmax,
            obj_at_goal=torch.linalg.norm(self.cube.pose.p - self.goal_site.pose.p, dim=1) <= self.goal_thresh,
        )
        cond = self._condition(out)
        out["subtask_condition"] = cond
        out["success"] = cond & ee_rest & robot_rest & is_static
        out["fail"] = torch.zeros_like(out["success"])  # timeouts from the TimeLimit, forces from the labeler
        return out

    def _condition(self, info: dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError

    def _get_obs_extra(self, info: dict) -> dict[str, torch.Tensor]:
        inv = self.base_pose.inv()
        obs = {"tcp_pose_wrt_base": (inv * self.agent.tcp.pose).raw_pose}
        if self.obs_mode_struct.use_state:
            obs["obj_pose_wrt_base"] = (inv * self.target_pose()).raw_pose
            if self.subtask == "place":
                obs["goal_pos_wrt_base"] = (inv * self.goal_site.pose).p
        obs["is_grasped"] = info["is_grasped"].float()[:, None]
        return obs

    def compute_dense_reward(self, obs: Any, action: Any, info: dict) -> torch.Tensor:
        reach = torch.linalg.norm(self.target_pose().p - self.agent.tcp.pose.p, dim=1)
        reward = 1 - torch.tanh(5 * reach) + info["subtask_condition"].float() * 2
        reward = reward + info["subtask_condition"].float() * (1 - torch.tanh(
            5 * torch.linalg.norm(self.agent.tcp.pose.p - self.ee_rest_world_pos, dim=1)))
        reward[info["success"]] = 5.0
        return reward

    def compute_normalized_dense_reward(self, obs: Any, action: Any, info: dict) -> torch.Tensor:
        return self.compute_dense_reward(obs=obs, action=action, info=info) / 5.0


@register_env("FetchPick-v1", max_episode_steps=200)
class FetchPickEnv(FetchHomeEnv):
    """Pick the red cube off the counter and return to the rest pose (see the module doc).

    **Success Conditions:** ``is_grasped`` & ``ee_rest`` & ``robot_rest`` (0.6 rad) & ``is_static``.
    """

    subtask = "pick"
    standoff = PICK_STANDOFF

    def _spawn_target_xy(self, env_idx: torch.Tensor) -> torch.Tensor:
        return self.cube.pose.p[env_idx, :2]

    def _condition(self, info: dict[str, torch.Tensor]) -> torch.Tensor:
        return info["is_grasped"]


@register_env("FetchPlace-v1", max_episode_steps=200)
class FetchPlaceEnv(FetchHomeEnv):
    """Place the held cube within 0.15 m of the goal on the side table, let go, return to rest.

    The cube starts between the closed fingers. **Success Conditions:** not ``is_grasped`` &
    ``obj_at_goal`` & ``ee_rest`` & ``robot_rest`` (0.2 rad) & ``is_static``.
    """

    subtask = "place"
    standoff = 0.65

    def _spawn_target_xy(self, env_idx: torch.Tensor) -> torch.Tensor:
        return self.goal_site.pose.p[env_idx, :2]

    def _facing(self, target: torch.Tensor) -> torch.Tensor:
        return torch.full((target.shape[0],), np.pi / 2)  # the side table is to the left (+y)

    def _after_spawn(self, env_idx: torch.Tensor) -> None:
        qpos = self.agent.robot.get_qpos()
        qpos[env_idx, 13:15] = CUBE_HALF  # fingers on the cube's faces
        self.agent.robot.set_qpos(qpos)
        self.agent.controller.reset()
        # the cube at the TCP, in the gripper's frame (its faces square with the fingers)
        self.cube.set_pose(self.agent.tcp.pose[env_idx] if len(env_idx) < self.num_envs else self.agent.tcp.pose)

    def _condition(self, info: dict[str, torch.Tensor]) -> torch.Tensor:
        return ~info["is_grasped"] & info["obj_at_goal"]


@register_env("FetchOpen-v1", max_episode_steps=200)
class FetchOpenEnv(FetchHomeEnv):
    """Open the shut drawer of the counter cabinet by its handle, return to rest.

    **Success Conditions:** ``articulation_open`` (q > qmin + 0.9 range) & ``ee_rest`` &
    ``robot_rest`` (0.2 rad) & ``is_static``.
    """

    subtask = "open"
    standoff = DRAWER_STANDOFF

    def _spawn_target_xy(self, env_idx: torch.Tensor) -> torch.Tensor:
        # the shut handle, from the cabinet pose just set (link poses may lag a set_pose)
        xy = self._cab_xy.clone()
        xy[:, 0] += HANDLE_GRASP_LOCAL[0]
        return xy

    def _condition(self, info: dict[str, torch.Tensor]) -> torch.Tensor:
        return info["articulation_open"]


@register_env("FetchClose-v1", max_episode_steps=200)
class FetchCloseEnv(FetchOpenEnv):
    """Push the open drawer shut, return to rest.

    **Success Conditions:** ``articulation_closed`` (q < qmin + 0.01 range) & ``ee_rest`` &
    ``robot_rest`` (0.2 rad) & ``is_static``.
    """

    subtask = "close"
    standoff = DRAWER_STANDOFF  # from the shut handle position, as Open

    def _condition(self, info: dict[str, torch.Tensor]) -> torch.Tensor:
        return info["articulation_closed"]
