"""SimplerEnv-style put-on tasks on the Panda, built offline from primitive shapes, with visual variants.

SimplerEnv (Li et al. 2024) evaluates image-conditioned policies on Bridge put-on tasks ("put carrot on
plate", "put eggplant into yellow basket", "stack the green block on the yellow block") and aggregates
over visual variants. Its WidowX and Google Robot assets and the Bridge scenes cannot be downloaded
here; this module builds the same family from what can: ManiSkill's Panda and table, and primitive
shapes (a plate is a flat cylinder, a basket a floor and four walls).

Tasks (``max_episode_steps`` as registered; :mod:`eve_gym.tasks.registry` horizon 160):

| id | instruction | source | target |
|---|---|---|---|
| ``PutCubeOnPlate-v1`` | "put the red cube on the plate" | 4 cm cube | plate, radius 8 cm |
| ``PutSphereInBasket-v1`` | "put the blue ball into the yellow basket" | ball, radius 2 cm | basket 14 cm, walls 5 cm |
| ``StackGreenOnYellow-v1`` | "stack the green block on the yellow block" | 3 cm cube | 3 cm cube (dynamic) |

Spawn: a side sign s = +-1, the source at y = s U(0.08, 0.16), the target at y = -s U(0.06, 0.14), both
at x = U(-0.08, 0.08); the source gets a yaw in U(-pi/4, pi/4); the arm starts as in PickCube (rest
pose plus N(0, ``robot_init_qpos_noise``)). All draws use ManiSkill's per-episode RNG.

Scoring, SimplerEnv's way (``PutOnInSceneEnv.evaluate``): ``src_on_target`` = the source centre lies
within the target's xy radius (+ 3 mm), above it and at most 2 cm above resting on it, and it touches
no table (on the target, not beside it): a held object hovering over the target counts, as in
SimplerEnv. ``success`` is stricter: ``src_on_target``, released (not grasped) and touching the
target (the env terminates on success; demos would otherwise end before the release). Partial
success: ``is_src_obj_grasped`` and ``consecutive_grasp`` (grasped for >= 5 consecutive steps)
now, and ``ever_grasped`` / ``ever_consecutive_grasp`` over the episode so far (SimplerEnv's ``episode_stats``);
``moved_correct_obj`` (moved > 3 cm in xy from its spawn). ``info["instruction"]`` holds the
instruction (also :meth:`SimplerTabletopEnv.get_language_instruction`, SimplerEnv's API).

Observations: ``state`` is PickCube's 42-D layout (qpos 9, qvel 9, is_grasped, tcp_pose 7, goal_pos 3 =
the place point, obj_pose 7, tcp_to_obj_pos 3, obj_to_goal_pos 3), so state pipelines built for
PickCube read it unchanged. Visual modes (``rgb``, ``rgb+depth``, ...) return only the policy
camera, ``policy_camera`` (:data:`POLICY_IMAGE_SIZE` square, ``policy_image_size=`` to change), and
proprioception (qpos, qvel, tcp_pose): no privileged object state. The verifier camera
``base_camera`` has the same pose and field of view at its own resolution (``sensor_size`` of
:func:`eve_gym.envs.make_env` sets only it), so the verifiers see what the policy sees.

Visual variants (``visual_variants={...}``): :mod:`eve_gym.tasks.simpler_variants`. The scripted expert:
:mod:`eve_gym.tasks.simpler_expert` (as a policy, ``load_policy("scripted:<task id>")``:
:mod:`eve_gym.policies.scripted`); its demonstrations: :func:`eve_gym.training.demos.generate_simpler_demos`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

from eve_gym.pixels import PixelLayout
from eve_gym.tasks.shifts import _axis_angle_quat, _quat_mul
from eve_gym.tasks.simpler_ids import (
    CLEARANCE,
    INSTRUCTIONS,
    PIXEL_IDS,
    POLICY_CAMERA,
    POLICY_IMAGE_SIZE,
    SIMPLER_IDS,
    VERIFIER_CAMERA,
    pixel_id,
)
from eve_gym.tasks.simpler_variants import (
    _AMBIENT,
    _FILL_LIGHT,
    _KEY_LIGHT,
    _NOMINAL_WALL,
    VisualVariants,
    _rgba,
    _visual_actor,
    check_variants,
)

__all__ = [
    "PIXEL_IDS",
    "POLICY_CAMERA",
    "POLICY_IMAGE_SIZE",
    "SIMPLER_IDS",
    "VERIFIER_CAMERA",
    "PutCubeOnPlateEnv",
    "PutSphereInBasketEnv",
    "SimplerTabletopEnv",
    "StackGreenOnYellowEnv",
    "pixel_id",
]

CAMERA_EYE, CAMERA_TARGET, CAMERA_FOV = (0.50, 0.20, 0.42), (-0.20, -0.05, 0.05), 0.95
"""A third-person view facing the robot from the front-left, as Bridge's ``3rd_view_camera``: the
workspace in the lower half, the robot and the back wall (the background) above it."""

_GRASP_STREAK = 5  # SimplerEnv's consecutive_grasp


class SimplerTabletopEnv(VisualVariants, BaseEnv):
    """Shared scene, cameras, variants and SimplerEnv scoring; subclasses build source and target.

    Args:
        robot_init_qpos_noise: std of the arm's initial joint noise (PickCube's 0.02).
        visual_variants: ``{kind: strength}`` with kinds in :data:`VISUAL_KINDS` (see the module docs).
        policy_image_size: side of the square policy camera image.
    """

    SUPPORTED_ROBOTS = ["panda"]
    instruction: str = ""
    source_half: float = 0.02
    """Half height of the source object (its centre rests this high on a surface)."""
    target_xy_radius: float = 0.08
    """How far (xy) from the target's centre the source's centre may lie and count as on it."""
    target_top: float = 0.012
    """Height of the target's support surface above the target actor's origin."""
    clearance: float = 0.05
    """The expert carries the source this far above the place point before lowering it."""
    target_name: str = "target"
    flat_pixels: bool = False
    """The ``...Pixels-v1`` ids: observe the policy camera and proprioception as one flat vector
    (:class:`eve_gym.pixels.PixelLayout`), whatever ``obs_mode`` was asked, so a pixel policy
    runs in the steering stack (whose history is a flat (B, O, D) tensor) with no wrapper added."""

    def __init__(
        self,
        *args,
        robot_uids: str = "panda",
        robot_init_qpos_noise: float = 0.02,
        visual_variants: dict | None = None,
        policy_image_size: int = POLICY_IMAGE_SIZE,
        **kwargs,
    ) -> None:
        self.robot_init_qpos_noise = float(robot_init_qpos_noise)
        self.visual_variants = check_variants(visual_variants or {})
        if int(policy_image_size) < 8:
            raise ValueError(f"`policy_image_size` must be >= 8, got {policy_image_size!r}")
        self.policy_image_size = int(policy_image_size)
        sc = dict(kwargs.pop("sensor_configs", None) or {})
        flat = {k: sc.pop(k) for k in list(sc) if k not in (POLICY_CAMERA, VERIFIER_CAMERA)}
        if flat:  # make_env's sensor_size (width/height for all cameras) is meant for the verifier camera
            sc[VERIFIER_CAMERA] = {**flat, **sc.get(VERIFIER_CAMERA, {})}
        self._grasp_streak = None
        self.pixel_layout = None
        if self.flat_pixels:
            kwargs["obs_mode"] = "rgb"
            self.pixel_layout = PixelLayout(25, (self.policy_image_size,) * 2 + (3,), POLICY_CAMERA)
        super().__init__(*args, robot_uids=robot_uids, sensor_configs=sc, **kwargs)

    def _flatten_raw_obs(self, obs):
        if self.pixel_layout is not None:
            return self.pixel_layout.flatten(obs)
        return super()._flatten_raw_obs(obs)

    @property
    def cube_half_size(self) -> float:
        """The source's half size (what :class:`~eve_gym.tasks.registry.TaskAdapter` reads as ``half_size``)."""
        return float(self.source_half)

    # ------------------------------------------------------------------ language
    def get_language_instruction(self, **kwargs) -> list[str]:
        """SimplerEnv's API: the instruction of every sub-scene."""
        return [self.instruction] * self.num_envs

    # ------------------------------------------------------------------ cameras and lights
    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(eye=list(CAMERA_EYE), target=list(CAMERA_TARGET))
        s = self.policy_image_size
        return [
            CameraConfig(POLICY_CAMERA, pose, s, s, CAMERA_FOV, 0.01, 100),
            CameraConfig(VERIFIER_CAMERA, pose, 128, 128, CAMERA_FOV, 0.01, 100),
        ]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.6, 0.7, 0.6], [0.0, 0.0, 0.1])
        return CameraConfig("render_camera", pose, 512, 512, 1, 0.01, 100)

    def _load_lighting(self, options: dict) -> None:
        self.scene.set_ambient_light([_AMBIENT] * 3)
        self.scene.add_directional_light(
            list(_KEY_LIGHT), [1, 1, 1], shadow=self.enable_shadow, shadow_scale=5, shadow_map_size=2048
        )
        self.scene.add_directional_light(list(_FILL_LIGHT), [1, 1, 1])

    def _load_agent(self, options: dict) -> None:
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    # ------------------------------------------------------------------ scene
    def _build_objects(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _load_scene(self, options: dict) -> None:
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self._build_objects()
        b = self.scene.create_actor_builder()  # visual only: behind the robot, what the camera sees beyond
        b.add_box_visual(
            half_size=[0.01, 2.0, 1.5], material=sapien.render.RenderMaterial(base_color=list(_NOMINAL_WALL))
        )
        b.initial_pose = sapien.Pose(p=[-1.1, 0, 0.4])
        self.back_wall = b.build_kinematic(name="back_wall")
        colors = ([0.9, 0.5, 0.1], [0.6, 0.2, 0.8], [0.1, 0.7, 0.7], [0.9, 0.9, 0.2])
        self.distractors = [
            _visual_actor(self.scene, f"distractor_{i}", shape, 0.025, c)
            for i, (shape, c) in enumerate(zip(("box", "ball", "cylinder", "capsule"), colors))
        ]

    def _sample_layout(self, rng, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        side = np.where(rng.uniform(0, 1) < 0.5, 1.0, -1.0)
        src = np.stack([rng.uniform(-0.08, 0.08), side * rng.uniform(0.08, 0.16)], -1).reshape(b, 2)
        tgt = np.stack([rng.uniform(-0.08, 0.08), -side * rng.uniform(0.06, 0.14)], -1).reshape(b, 2)
        yaw = np.asarray(rng.uniform(-np.pi / 4, np.pi / 4)).reshape(b)
        return src, tgt, yaw

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            src, tgt, yaw = self._sample_layout(self._batched_episode_rng[env_idx], b)
            p = torch.zeros((b, 3))
            p[:, :2] = torch.as_tensor(src, dtype=torch.float32)
            p[:, 2] = self.source_half
            half = torch.as_tensor(yaw / 2, dtype=torch.float32)
            q = torch.stack([half.cos(), torch.zeros(b), torch.zeros(b), half.sin()], -1)
            self.source.set_pose(Pose.create_from_pq(p, q))
            t = torch.zeros((b, 3))
            t[:, :2] = torch.as_tensor(tgt, dtype=torch.float32)
            t[:, 2] = self._target_z()
            self.target.set_pose(Pose.create_from_pq(t))
            if self._grasp_streak is None or len(self._grasp_streak) != self.num_envs:
                self._grasp_streak = torch.zeros(self.num_envs, dtype=torch.long)
                self._ever = {
                    k: torch.zeros(self.num_envs, dtype=torch.bool) for k in ("ever_grasped", "ever_consecutive_grasp")
                }
                self._src_start = torch.zeros((self.num_envs, 3))
            self._grasp_streak[env_idx] = 0
            for v in self._ever.values():
                v[env_idx] = False
            self._src_start[env_idx] = p
            self._layout = (src, tgt)
            self._apply_visual_variants()

    def _target_z(self) -> float:
        return 0.0

    # ------------------------------------------------------------------ visual variants (pcam: the camera mount)
    def _move_cameras(self, rng, s: float) -> None:
        dp = rng.normal(0.0, s, size=3)
        axis, angle = rng.normal(size=3), float(rng.normal(0.0, s))
        p0 = sapien_utils.look_at(eye=list(CAMERA_EYE), target=list(CAMERA_TARGET))
        p0_raw = np.asarray(p0.raw_pose, np.float64).reshape(-1, 7)[0]
        q = _quat_mul(_axis_angle_quat(axis, angle), p0_raw[3:])
        pose = sapien.Pose(p=(p0_raw[:3] + dp).astype(np.float32), q=(q / np.linalg.norm(q)).astype(np.float32))
        for name in (POLICY_CAMERA, VERIFIER_CAMERA):
            self._sensors[name].camera.set_local_pose(pose)

    # ------------------------------------------------------------------ observations
    def _place_point(self) -> torch.Tensor:
        p = self.target.pose.p.clone()
        p[:, 2] += self.target_top + self.source_half
        return p

    def _get_obs_extra(self, info: dict):
        obs = dict(tcp_pose=self.agent.tcp_pose.raw_pose)
        if "state" in self.obs_mode:
            goal = self._place_point()
            obs = dict(
                is_grasped=info["is_grasped"],
                tcp_pose=self.agent.tcp_pose.raw_pose,
                goal_pos=goal,
                obj_pose=self.source.pose.raw_pose,
                tcp_to_obj_pos=self.source.pose.p - self.agent.tcp_pose.p,
                obj_to_goal_pos=goal - self.source.pose.p,
            )
        return obs

    def _get_obs_with_sensor_data(self, info: dict, apply_texture_transforms: bool = True) -> dict:
        """Only the policy camera is rendered for observations (the verifier camera on demand)."""
        for obj in self._hidden_objects:
            obj.hide_visual()
        self.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        cam = self._sensors[POLICY_CAMERA]
        cam.capture()
        tex = self.obs_mode_struct.visual
        data = cam.get_obs(
            rgb=tex.rgb,
            depth=tex.depth,
            position=tex.position,
            segmentation=tex.segmentation,
            normal=tex.normal,
            albedo=tex.albedo,
            apply_texture_transforms=apply_texture_transforms,
        )
        return dict(
            agent=self._get_obs_agent(),
            extra=self._get_obs_extra(info),
            sensor_param={POLICY_CAMERA: cam.get_params()},
            sensor_data={POLICY_CAMERA: data},
        )

    # ------------------------------------------------------------------ scoring
    def _on_target_z(self, offset_z: torch.Tensor) -> torch.Tensor:
        rest = offset_z - self.target_top - self.source_half
        return (offset_z > 0) & (rest <= 0.02)

    def evaluate(self) -> dict:
        src, tgt = self.source.pose.p, self.target.pose.p
        off = src - tgt
        xy_flag = torch.linalg.norm(off[:, :2], dim=1) <= self.target_xy_radius + 0.003
        table = torch.linalg.norm(self.scene.get_pairwise_contact_forces(self.source, self.table_scene.table), dim=1)
        src_on_target = xy_flag & self._on_target_z(off[:, 2]) & (table <= 1e-3)
        grasped = self.agent.is_grasping(self.source)
        touch = torch.linalg.norm(self.scene.get_pairwise_contact_forces(self.source, self.target), dim=1)
        released = src_on_target & ~grasped & (touch > 1e-3)
        if self._grasp_streak is None:  # evaluate() before the first episode initialisation
            self._grasp_streak = torch.zeros(self.num_envs, dtype=torch.long)
            self._ever = {
                k: torch.zeros(self.num_envs, dtype=torch.bool) for k in ("ever_grasped", "ever_consecutive_grasp")
            }
            self._src_start = src.clone()
        self._grasp_streak = torch.where(grasped, self._grasp_streak + 1, torch.zeros_like(self._grasp_streak))
        streak = self._grasp_streak >= _GRASP_STREAK
        self._ever["ever_grasped"] |= grasped
        self._ever["ever_consecutive_grasp"] |= streak
        moved = torch.linalg.norm(src[:, :2] - self._src_start[:, :2], dim=1) > 0.03
        return {
            "success": released,
            "src_on_target": src_on_target,
            "is_src_obj_grasped": grasped,
            "consecutive_grasp": streak,
            "moved_correct_obj": moved,
            "is_grasped": grasped,
            "ever_grasped": self._ever["ever_grasped"].clone(),
            "ever_consecutive_grasp": self._ever["ever_consecutive_grasp"].clone(),
            "instruction": self.get_language_instruction(),
        }

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        reach = 1 - torch.tanh(5 * torch.linalg.norm(self.source.pose.p - self.agent.tcp_pose.p, dim=1))
        grasped = info["is_grasped"].float()
        place = 1 - torch.tanh(5 * torch.linalg.norm(self._place_point() - self.source.pose.p, dim=1))
        reward = reach + grasped + place * grasped + 2 * place * (1 - grasped) * info["moved_correct_obj"].float()
        reward[info["success"]] = 5.0
        return reward

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs=obs, action=action, info=info) / 5.0


def _kinematic(scene, name: str, builder_fn, color) -> Any:
    b = scene.create_actor_builder()
    builder_fn(b, sapien.render.RenderMaterial(base_color=_rgba(color)))
    b.initial_pose = sapien.Pose(p=[0, 0, 0.1])
    return b.build_kinematic(name=name)


@register_env("PutCubeOnPlate-v1", max_episode_steps=160)
class PutCubeOnPlateEnv(SimplerTabletopEnv):
    """SimplerEnv's "put carrot on plate", with a 4 cm red cube and a plate of radius 8 cm."""

    instruction, clearance = INSTRUCTIONS["PutCubeOnPlate-v1"], CLEARANCE["PutCubeOnPlate-v1"]
    plate_radius, plate_half = 0.08, 0.006
    target_xy_radius, target_top, source_half = 0.08, 0.006, 0.02

    def _build_objects(self) -> None:
        self.source = actors.build_cube(
            self.scene,
            half_size=self.source_half,
            color=[0.85, 0.1, 0.1, 1],
            name="cube",
            initial_pose=sapien.Pose(p=[0, 0, 0.02]),
        )
        r, h = self.plate_radius, self.plate_half
        up = sapien.Pose(q=[0.7071068, 0, 0.7071068, 0])  # SAPIEN cylinders lie along x: stand it on z

        def plate(b, mat):
            b.add_cylinder_collision(radius=r, half_length=h, pose=up)
            b.add_cylinder_visual(radius=r, half_length=h, material=mat, pose=up)

        self.target = _kinematic(self.scene, "plate", plate, [0.92, 0.92, 0.88])

    def _target_z(self) -> float:
        return self.plate_half

    @property
    def cube(self):
        return self.source


@register_env("PutSphereInBasket-v1", max_episode_steps=160)
class PutSphereInBasketEnv(SimplerTabletopEnv):
    """SimplerEnv's "put eggplant into yellow basket", with a blue ball and a box basket."""

    instruction = "put the blue ball into the yellow basket"
    inner, wall_h, wall_t, floor_t = 0.07, 0.05, 0.006, 0.004
    target_xy_radius, source_half, clearance = 0.05, 0.02, 0.08

    @property
    def target_top(self) -> float:  # the floor's top, above the basket origin (the floor's centre)
        return self.floor_t

    def _build_objects(self) -> None:
        self.source = actors.build_sphere(
            self.scene,
            radius=self.source_half,
            color=[0.1, 0.25, 0.9, 1],
            name="ball",
            initial_pose=sapien.Pose(p=[0, 0, 0.02]),
        )
        a, h, t, f = self.inner, self.wall_h, self.wall_t, self.floor_t

        def basket(b, mat):
            parts = [((0, 0, 0), (a + t, a + t, f))]
            parts += [((sx * (a + t / 2), 0, h / 2), (t / 2, a + t, h / 2)) for sx in (-1, 1)]
            parts += [((0, sy * (a + t / 2), h / 2), (a + t, t / 2, h / 2)) for sy in (-1, 1)]
            for p, half in parts:
                b.add_box_collision(pose=sapien.Pose(p=list(p)), half_size=list(half))
                b.add_box_visual(pose=sapien.Pose(p=list(p)), half_size=list(half), material=mat)

        self.target = _kinematic(self.scene, "basket", basket, [0.9, 0.75, 0.15])

    def _target_z(self) -> float:
        return self.floor_t

    def _on_target_z(self, offset_z: torch.Tensor) -> torch.Tensor:  # inside: below the walls' top
        return (offset_z > 0) & (offset_z - self.target_top - self.source_half <= 0.02)


@register_env("StackGreenOnYellow-v1", max_episode_steps=160)
class StackGreenOnYellowEnv(SimplerTabletopEnv):
    """SimplerEnv's "stack the green block on the yellow block" (3 cm cubes; the yellow one is dynamic)."""

    instruction, clearance = INSTRUCTIONS["StackGreenOnYellow-v1"], CLEARANCE["StackGreenOnYellow-v1"]
    target_xy_radius, target_top, source_half = 0.015 * np.sqrt(2), 0.015, 0.015

    def _build_objects(self) -> None:
        self.source = actors.build_cube(
            self.scene,
            half_size=0.015,
            color=[0.1, 0.7, 0.2, 1],
            name="green_cube",
            initial_pose=sapien.Pose(p=[0, 0, 0.015]),
        )
        self.target = actors.build_cube(
            self.scene,
            half_size=0.015,
            color=[0.95, 0.85, 0.1, 1],
            name="yellow_cube",
            initial_pose=sapien.Pose(p=[0.1, 0, 0.015]),
        )

    def _target_z(self) -> float:
        return 0.015


_CLASSES = {
    "PutCubeOnPlate-v1": PutCubeOnPlateEnv,
    "PutSphereInBasket-v1": PutSphereInBasketEnv,
    "StackGreenOnYellow-v1": StackGreenOnYellowEnv,
}


for _id, _cls in list(_CLASSES.items()):
    _pix = type(
        _cls.__name__.replace("Env", "PixelsEnv"),
        (_cls,),
        {
            "flat_pixels": True,
            "__module__": __name__,
            "__doc__": f"{_id} observed as flat pixels (policy camera + proprioception; see SimplerTabletopEnv).",
        },
    )
    register_env(pixel_id(_id), max_episode_steps=160)(_pix)
    globals()[_pix.__name__] = _pix
