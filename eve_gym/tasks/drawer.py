"""Tabletop drawer tasks (open / close) built from primitive boxes, with a scripted controller."""

from __future__ import annotations

from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.agents.robots import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs import Articulation, Link, Pose
from mani_skill.utils.structs.types import Array

__all__ = [
    "CloseDrawerEnv",
    "DrawerEnv",
    "OpenDrawerEnv",
    "build_drawer_cabinet",
    "drawer_controller",
]

# Cabinet geometry, in the cabinet frame: origin at the centre of its footprint on the table,
# x pointing away from the robot, so the open front faces -x (the robot).
DEPTH, WIDTH, HEIGHT, WALL = 0.30, 0.30, 0.16, 0.01
GAP = 0.004  # clearance between the drawer and the shell
TRAVEL = 0.2  # prismatic joint range [0, TRAVEL] in metres
HANDLE_HALF = (0.025, 0.01, 0.015)  # a fin sticking out of the drawer front: long in x, thin in y
HANDLE_Z = HEIGHT - 0.045
# The point the gripper holds: near the outer end of the fin, in the drawer link frame.
HANDLE_GRASP_LOCAL = (-DEPTH / 2 - 2 * HANDLE_HALF[0] + 0.015, 0.0, HANDLE_Z)
CABINET_XY = (0.14, 0.0)


def _box(link: Any, centre: tuple[float, ...], half: tuple[float, ...], color: Any) -> None:
    """Adds one box as collision and visual to a link builder."""
    pose = sapien.Pose(p=list(centre))
    link.add_box_collision(pose=pose, half_size=list(half))
    link.add_box_visual(
        pose=pose, half_size=list(half), material=sapien.render.RenderMaterial(base_color=color)
    )


DRAWER_DAMPING = 5.0
"""The drawer joint's passive damping (N s/m) unless a shift sets it (``ddamp<s>`` scales it)."""


def build_drawer_cabinet(scene: Any, name: str = "cabinet", *, damping: float = DRAWER_DAMPING) -> Articulation:
    """Builds a fixed box cabinet with one drawer on a prismatic joint (q = 0 shut, TRAVEL open).

    The drawer link carries the handle; its joint moves it along the cabinet's -x axis, resisted by
    the joint's passive ``damping`` (N s/m).
    """
    builder = scene.create_articulation_builder()
    builder.initial_pose = sapien.Pose(p=[CABINET_XY[0], CABINET_XY[1], 0.0])
    shell_color, drawer_color, handle_color = [0.55, 0.35, 0.2, 1], [0.85, 0.75, 0.55, 1], [0.1, 0.1, 0.1, 1]

    body = builder.create_link_builder()
    body.set_name("body")
    d, w, h, t = DEPTH / 2, WIDTH / 2, HEIGHT, WALL
    _box(body, (0, 0, t / 2), (d, w, t / 2), shell_color)  # floor
    _box(body, (0, 0, h - t / 2), (d, w, t / 2), shell_color)  # roof
    _box(body, (0, w - t / 2, h / 2), (d, t / 2, h / 2), shell_color)  # left wall
    _box(body, (0, -w + t / 2, h / 2), (d, t / 2, h / 2), shell_color)  # right wall
    _box(body, (d - t / 2, 0, h / 2), (t / 2, w, h / 2), shell_color)  # back wall

    drawer = builder.create_link_builder(body)
    drawer.set_name("drawer")
    x0, x1 = -d, d - t - GAP  # drawer extent in x when shut
    dw = w - t - GAP  # drawer half width
    z0, z1 = t + GAP, h - t - GAP  # drawer extent in z
    side_h = (z1 - z0) * 0.6  # low side walls, so the tray is easy to see
    _box(drawer, (x0 + t / 2, 0, (z0 + z1) / 2), (t / 2, dw, (z1 - z0) / 2), drawer_color)  # front
    _box(drawer, ((x0 + x1) / 2, 0, z0 + t / 2), ((x1 - x0) / 2, dw, t / 2), drawer_color)  # bottom
    _box(drawer, (x1 - t / 2, 0, z0 + side_h / 2), (t / 2, dw, side_h / 2), drawer_color)  # back
    for sign in (1, -1):
        _box(
            drawer,
            ((x0 + x1) / 2, sign * (dw - t / 2), z0 + side_h / 2),
            ((x1 - x0) / 2, t / 2, side_h / 2),
            drawer_color,
        )
    _box(drawer, (x0 - HANDLE_HALF[0], 0, HANDLE_Z), HANDLE_HALF, handle_color)  # handle fin
    # The joint frame is the cabinet frame turned half a turn about z, so q > 0 slides the drawer
    # out along the cabinet's -x axis, towards the robot.
    turn = sapien.Pose(q=[0, 0, 0, 1])
    drawer.set_joint_name("drawer_joint")
    drawer.set_joint_properties(
        type="prismatic",
        limits=[[0.0, TRAVEL]],
        pose_in_parent=turn,
        pose_in_child=turn,
        friction=0.0,
        damping=float(damping),
    )
    return builder.build(name=name, fix_root_link=True)


class DrawerQuantities:
    """The drawer's joint limits, opening, handle pose and opening direction, for any env that holds a
    :func:`build_drawer_cabinet` as ``self.cabinet`` / ``self.drawer`` / ``self.drawer_joint`` (the
    tabletop drawer tasks and the Fetch home scene)."""

    def _qlimits(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,) lower and upper limits of the drawer joint."""
        limits = self.drawer_joint.limits.reshape(-1, 2).to(self.device)
        return limits[:, 0], limits[:, 1]

    @property
    def drawer_qpos(self) -> torch.Tensor:
        """(B,) drawer opening in metres."""
        return self.drawer_joint.qpos.reshape(-1)

    @property
    def handle_pose(self) -> Pose:
        """(B,) world pose of the handle grasp point (the drawer link's orientation)."""
        drawer = self.drawer.pose
        local = torch.tensor(HANDLE_GRASP_LOCAL, device=self.device, dtype=torch.float32)
        return drawer * Pose.create_from_pq(p=local.expand(drawer.p.shape[0], 3))

    @property
    def open_direction(self) -> torch.Tensor:
        """(B, 3) unit world vector along which the drawer opens (the cabinet's -x axis)."""
        return -self.cabinet.pose.to_transformation_matrix()[:, :3, 0]


class DrawerEnv(DrawerQuantities, BaseEnv):
    """Base of the drawer tasks; subclasses set ``start_open`` and the success predicate.

    **Task Description:**
    A box cabinet stands on the table in front of a Panda arm, its drawer facing the robot, with a
    thin fin handle on the drawer front. The drawer slides on a prismatic joint with range
    [0, 0.2] m.

    **Randomizations:**
    - the cabinet's xy position is jittered by U(-0.03, 0.03) m in x and U(-0.05, 0.05) m in y
      around (0.14, 0), and its yaw by U(-0.15, 0.15) rad, drawn from ``_batched_episode_rng``
      (so the CPU and GPU backends agree for a seed)
    - the robot's initial joint positions get N(0, robot_init_qpos_noise) noise (TableSceneBuilder)

    **Success Conditions:**
    - see the subclass.
    """

    SUPPORTED_ROBOTS = ["panda"]
    agent: Panda

    start_open: bool = False
    open_frac = 0.9  # MS-HAB's articulation_open threshold
    closed_frac = 0.01  # MS-HAB's articulation_closed threshold
    xy_jitter = (0.03, 0.05)
    yaw_jitter = 0.15

    def __init__(
        self, *args: Any, robot_uids: str = "panda", robot_init_qpos_noise: float = 0.02, **kwargs: Any
    ):
        self.robot_init_qpos_noise = robot_init_qpos_noise
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    @property
    def _default_sensor_configs(self) -> list[CameraConfig]:
        # from the robot's left, above and in front of the cabinet: sees the drawer front and tray
        pose = sapien_utils.look_at(eye=[-0.25, 0.5, 0.45], target=[0.05, 0.0, 0.08])
        return [
            CameraConfig("base_camera", pose=pose, width=128, height=128, fov=np.pi / 2, near=0.01, far=100)
        ]

    @property
    def _default_human_render_camera_configs(self) -> CameraConfig:
        pose = sapien_utils.look_at([-0.4, 0.7, 0.6], [0.05, 0.0, 0.1])
        return CameraConfig("render_camera", pose=pose, width=512, height=512, fov=1, near=0.01, far=100)

    def _load_agent(self, options: dict) -> None:
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_scene(self, options: dict) -> None:
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self.cabinet = build_drawer_cabinet(self.scene)
        self.drawer: Link = self.cabinet.links_map["drawer"]
        self.drawer_joint = self.cabinet.joints_map["drawer_joint"]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            rng = self._batched_episode_rng[env_idx]
            jx, jy = self.xy_jitter
            draws = np.stack(
                [rng.uniform(-jx, jx), rng.uniform(-jy, jy), rng.uniform(-self.yaw_jitter, self.yaw_jitter)],
                1,
            )
            draws = torch.as_tensor(draws, dtype=torch.float32, device=self.device)  # (b, 3): dx, dy, yaw
            xyz = torch.zeros((b, 3))
            xyz[:, 0] = CABINET_XY[0] + draws[:, 0]
            xyz[:, 1] = CABINET_XY[1] + draws[:, 1]
            half_yaw = draws[:, 2] / 2  # a turn about z: q = (cos(yaw/2), 0, 0, sin(yaw/2)), wxyz
            quat = torch.stack([half_yaw.cos(), 0 * half_yaw, 0 * half_yaw, half_yaw.sin()], 1)
            self.cabinet.set_pose(Pose.create_from_pq(p=xyz, q=quat))
            qmin, qmax = self._qlimits()
            start = qmax[env_idx] if self.start_open else qmin[env_idx]
            self.cabinet.set_qpos(start[:, None])
            self.cabinet.set_qvel(torch.zeros((b, 1)))

    # ------------------------------------------------------------------------------------------
    # evaluate, observations, reward (the drawer quantities come from DrawerQuantities).

    def evaluate(self) -> dict[str, torch.Tensor]:
        qpos = self.drawer_qpos
        qmin, qmax = self._qlimits()
        is_open = qpos > qmin + self.open_frac * (qmax - qmin)
        is_closed = qpos < qmin + self.closed_frac * (qmax - qmin)
        success = self._success(is_open, is_closed)
        return {
            "success": success,
            # no task-level failure: timeouts come from the TimeLimit, force limits from EventSignals
            "fail": torch.zeros_like(success),
            "articulation_open": is_open,
            "articulation_closed": is_closed,
            "handle_active_joint_qpos": qpos,
            "handle_active_joint_qmin": qmin,
            "handle_active_joint_qmax": qmax,
            "is_grasped": self.agent.is_grasping(self.drawer, max_angle=30),
        }

    def _success(self, is_open: torch.Tensor, is_closed: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _get_obs_extra(self, info: dict) -> dict[str, torch.Tensor]:
        obs = dict(tcp_pose=self.agent.tcp.pose.raw_pose)
        if self.obs_mode_struct.use_state:
            handle = self.handle_pose
            obs.update(
                handle_pose=handle.raw_pose,
                tcp_to_handle_pos=handle.p - self.agent.tcp.pose.p,
                drawer_qpos=self.drawer_qpos[:, None],
            )
        return obs

    def compute_dense_reward(self, obs: Any, action: Array, info: dict) -> torch.Tensor:
        tcp_to_handle = torch.linalg.norm(self.handle_pose.p - self.agent.tcp.pose.p, dim=1)
        reward = 1 - torch.tanh(5 * tcp_to_handle)
        reward = reward + info["is_grasped"].float()
        qmin, qmax = self._qlimits()
        frac = (info["handle_active_joint_qpos"] - qmin) / (qmax - qmin)
        progress = 1 - frac if self.start_open else frac
        reward = reward + progress.clamp(0, 1)
        reward[info["success"]] = 4.0
        return reward

    def compute_normalized_dense_reward(self, obs: Any, action: Array, info: dict) -> torch.Tensor:
        return self.compute_dense_reward(obs=obs, action=action, info=info) / 4.0


@register_env("OpenDrawer-v1", max_episode_steps=200)
class OpenDrawerEnv(DrawerEnv):
    """
    **Task Description:**
    A box cabinet stands on the table in front of a Panda arm, its drawer facing the robot and
    shut. Pull the drawer open by its fin handle. The drawer slides on a prismatic joint with
    range [0, 0.2] m.

    **Randomizations:**
    - the cabinet's position is jittered by U(-0.03, 0.03) m in x and U(-0.05, 0.05) m in y around
      (0.14, 0), and its yaw by U(-0.15, 0.15) rad, drawn from ManiSkill's ``_batched_episode_rng``
    - the robot's initial joint positions get N(0, robot_init_qpos_noise) noise (TableSceneBuilder)

    **Success Conditions:**
    - the drawer joint q > qmin + 0.9 (qmax - qmin) (MS-HAB's ``articulation_open``).
    """

    start_open = False

    def _success(self, is_open: torch.Tensor, is_closed: torch.Tensor) -> torch.Tensor:
        return is_open


@register_env("CloseDrawer-v1", max_episode_steps=200)
class CloseDrawerEnv(DrawerEnv):
    """
    **Task Description:**
    A box cabinet stands on the table in front of a Panda arm, its drawer facing the robot and
    fully open (0.2 m). Push the drawer shut. The drawer slides on a prismatic joint with range
    [0, 0.2] m.

    **Randomizations:**
    - the cabinet's position is jittered by U(-0.03, 0.03) m in x and U(-0.05, 0.05) m in y around
      (0.14, 0), and its yaw by U(-0.15, 0.15) rad, drawn from ManiSkill's ``_batched_episode_rng``
    - the robot's initial joint positions get N(0, robot_init_qpos_noise) noise (TableSceneBuilder)

    **Success Conditions:**
    - the drawer joint q < qmin + 0.01 (qmax - qmin) (MS-HAB's ``articulation_closed``).
    """

    start_open = True

    def _success(self, is_open: torch.Tensor, is_closed: torch.Tensor) -> torch.Tensor:
        return is_closed


# ---------------------------------------------------------------------------------------------
# Scripted controller (tests only).

_STEP = 0.1  # metres per unit of pd_ee_delta_pos action


def drawer_controller(env: Any, obs: Any = None, *, mode: str | None = None) -> torch.Tensor:
    """A crude scripted policy for the drawer tasks, in ``pd_ee_delta_pos`` (B, 4) actions.

    It reads the privileged state from the unwrapped env (``obs`` is accepted for a policy-like
    signature and ignored): go above the handle with the gripper open, descend, close on the fin,
    and once the fingers hold it, slide along the drawer axis to the far joint limit, then hold
    still. It is stateless: each step is chosen from the current state alone.

    Args:
        env: A drawer env, wrapped or not.
        obs: Ignored.
        mode: ``"open"`` or ``"close"``; ``None`` picks the env's own task.

    Returns:
        (B, 4) float actions ``(dx, dy, dz, gripper)`` in [-1, 1]; gripper +1 open, -1 closed.
    """
    base: DrawerEnv = env.unwrapped
    if mode is None:
        mode = "close" if base.start_open else "open"
    if mode not in ("open", "close"):
        raise ValueError(f"`mode` must be 'open' or 'close', got {mode!r}")
    tcp = base.agent.tcp.pose.p
    handle = base.handle_pose.p
    error = handle - tcp
    dist = torch.linalg.norm(error, dim=1)
    grasped = base.agent.is_grasping(base.drawer, max_angle=30)
    qpos = base.drawer_qpos
    qmin, qmax = base._qlimits()
    target_q = qmax if mode == "open" else qmin
    done = (qpos > qmin + 0.95 * (qmax - qmin)) if mode == "open" else (qpos < qmin + 0.005 * (qmax - qmin))

    above = handle.clone()
    above[:, 2] += 0.08
    xy_far = torch.linalg.norm(error[:, :2], dim=1) > 0.01
    high = tcp[:, 2] > handle[:, 2] + 0.01
    # approach: above the handle first, then straight down onto it
    goal = torch.where((xy_far & high)[:, None], above, handle)
    move = goal - tcp
    near = dist < 0.015
    # while holding the fin, slide along the drawer axis towards the target limit
    slide = base.open_direction * (target_q - qpos)[:, None] + error
    move = torch.where((near | grasped)[:, None], error, move)
    move = torch.where(grasped[:, None], slide, move)
    move = torch.where(done[:, None], torch.zeros_like(move), move)
    move = _clip_norm(move, 0.03)
    gripper = torch.where(near | grasped, -1.0, 1.0)
    action = torch.cat([move / _STEP, gripper[:, None]], dim=1)
    return action.clamp(-1, 1)


def _clip_norm(v: torch.Tensor, max_norm: float) -> torch.Tensor:
    norm = torch.linalg.norm(v, dim=1, keepdim=True).clamp_min(1e-9)
    return v * (max_norm / norm).clamp(max=1.0)
