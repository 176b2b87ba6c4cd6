"""SimplerEnv-style put-on tasks on the Panda, built offline from primitive shapes, with visual variants.

SimplerEnv (Li et al. 2024) evaluates image-conditioned policies on Bridge put-on tasks ("put carrot on
plate", "put eggplant into yellow basket", "stack the green block on the yellow block") and aggregates
over visual variants. Its WidowX and Google Robot assets and the Bridge scenes cannot be downloaded
here; this module builds the same family from what can: ManiSkill's Panda and table, and primitive
shapes (a plate is a flat cylinder, a basket a floor and four walls).

Tasks (``max_episode_steps`` as registered; :mod:`eve_gym.tasks.adapters` horizon 160):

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

Visual variants (``visual_variants={...}``, shift tokens of :mod:`eve_gym.tasks.shifts`): each
changes only what the cameras see (render materials, lights, camera poses, visual-only actors);
never a collision shape, a mass or a pose of anything that collides. Drawn at every reset from a
generator seeded by the episode seed (the task's own draws are untouched), so the same seed gives
the same variant in every arm:

* ``light<s>``: both directional lights and the ambient scaled by 1 + s U(-0.6, 0.6) and tinted
  by 1 + s U(-0.15, 0.15) per channel; the key light turned by s U(-pi, pi) about z and by
  s U(-0.4, 0.4) rad in elevation.
* ``tabletex<s>``: the table top's texture replaced: its wood colour blended toward a random colour
  by s, with stripes of random angle and frequency and contrast 0.5 s.
* ``bg<s>``: the back wall's and the floor's colours blended toward random saturated colours by s.
* ``distract<n>``: n (<= 4) visual-only shapes (box, ball, cylinder, capsule) of random colour on
  the table, >= 8 cm from the source and the target's rim.
* ``pcam<s>``: the camera mount (policy and verifier camera together) moved by N(0, s) m per axis
  and turned N(0, s) rad about a random axis.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

from eve_gym.tasks.adapters import TaskAdapter, _pick_then, register_task

__all__ = [
    "PIXEL_IDS",
    "POLICY_CAMERA",
    "POLICY_IMAGE_SIZE",
    "SIMPLER_IDS",
    "VISUAL_KINDS",
    "PutCubeOnPlateEnv",
    "PutSphereInBasketEnv",
    "ScriptedChunkPolicy",
    "SimplerTabletopEnv",
    "StackGreenOnYellowEnv",
    "expert_action",
    "generate_simpler_demos",
    "pixel_id",
    "scripted_policy",
]

POLICY_CAMERA = "policy_camera"
"""The camera a pixel-conditioned policy observes."""
VERIFIER_CAMERA = "base_camera"
POLICY_IMAGE_SIZE = 64
CAMERA_EYE, CAMERA_TARGET, CAMERA_FOV = (0.50, 0.20, 0.42), (-0.20, -0.05, 0.05), 0.95
"""A third-person view facing the robot from the front-left, as Bridge's ``3rd_view_camera``: the
workspace in the lower half, the robot and the back wall (the background) above it."""

VISUAL_KINDS = ("light", "tabletex", "bg", "distract", "pcam")
"""Keys of ``visual_variants`` (shift tokens ``light<s>``, ``tabletex<s>``, ``bg<s>``, ``distract<n>``,
``pcam<s>``)."""
MAX_DISTRACTORS = 4
_PARK = (0.0, 0.0, -20.0)  # distractors not in use wait out of every view
_NOMINAL_WALL, _NOMINAL_FLOOR = (0.62, 0.64, 0.66, 1.0), (0.30, 0.30, 0.32, 1.0)
_KEY_LIGHT, _FILL_LIGHT, _AMBIENT = (1.0, 1.0, -1.0), (0.0, 0.0, -1.0), 0.3
_GRASP_STREAK = 5  # SimplerEnv's consecutive_grasp


def _rgba(c) -> list[float]:
    c = [float(x) for x in c]
    return c + [1.0] * (4 - len(c))


def _visual_actor(scene, name: str, shape: str, size: float, color) -> Any:
    b = scene.create_actor_builder()
    mat = sapien.render.RenderMaterial(base_color=_rgba(color))
    if shape == "box":
        b.add_box_visual(half_size=[size, size * 0.7, size], material=mat)
    elif shape == "ball":
        b.add_sphere_visual(radius=size, material=mat)
    elif shape == "cylinder":
        b.add_cylinder_visual(radius=size * 0.7, half_length=size * 1.2, material=mat,
                              pose=sapien.Pose(q=[0.7071068, 0, 0.7071068, 0]))
    else:
        b.add_capsule_visual(radius=size * 0.6, half_length=size, material=mat)
    b.initial_pose = sapien.Pose(p=list(_PARK))
    return b.build_kinematic(name=name)


def _shape_materials(actor) -> list:
    out = []
    for obj in actor._objs:
        body = obj.find_component_by_type(sapien.render.RenderBodyComponent)
        for shape in body.render_shapes:
            out.extend(part.material for part in shape.parts)
    return out


def _quat_from_x(direction: np.ndarray) -> np.ndarray:
    return np.asarray(sapien.math.shortest_rotation([1, 0, 0], direction.astype(np.float32)), np.float64)


def _vivid(rng: np.random.Generator) -> np.ndarray:
    """A random saturated colour (uniform hue), so a background variant never looks like the grey nominal."""
    import colorsys

    return np.array(colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(0.6, 1.0), rng.uniform(0.35, 0.95)))


def _stripes(rng: np.random.Generator, base: np.ndarray, contrast: float, size: int = 64) -> np.ndarray:
    """(size, size, 4) uint8 RGBA: ``base`` colour with stripes at a random angle and frequency."""
    angle, freq = rng.uniform(0, np.pi), rng.uniform(3.0, 12.0)
    u, v = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    wave = np.sin(2 * np.pi * freq * (u * np.cos(angle) + v * np.sin(angle)) / size)
    img = base[None, None, :3] * (1.0 + contrast * wave[..., None])
    rgba = np.concatenate([np.clip(img, 0, 1), np.ones((size, size, 1))], -1)
    return (rgba * 255).astype(np.uint8)


class SimplerTabletopEnv(BaseEnv):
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
    (:class:`eve_gym.policies.vision.PixelLayout`), whatever ``obs_mode`` was asked, so a pixel policy
    runs in the steering stack (whose history is a flat (B, O, D) tensor) with no wrapper added."""

    def __init__(self, *args, robot_uids: str = "panda", robot_init_qpos_noise: float = 0.02,
                 visual_variants: dict | None = None, policy_image_size: int = POLICY_IMAGE_SIZE,
                 **kwargs) -> None:
        self.robot_init_qpos_noise = float(robot_init_qpos_noise)
        self.visual_variants = _check_variants(visual_variants or {})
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
            from eve_gym.policies.vision import PixelLayout

            kwargs["obs_mode"] = "rgb"
            self.pixel_layout = PixelLayout(25, (self.policy_image_size,) * 2 + (3,), POLICY_CAMERA)
        super().__init__(*args, robot_uids=robot_uids, sensor_configs=sc, **kwargs)

    def _flatten_raw_obs(self, obs):
        if self.pixel_layout is not None:
            return self.pixel_layout.flatten(obs)
        return super()._flatten_raw_obs(obs)

    @property
    def cube_half_size(self) -> float:
        """The source's half size (what :class:`~eve_gym.tasks.adapters.TaskAdapter` reads as ``half_size``)."""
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
        return [CameraConfig(POLICY_CAMERA, pose, s, s, CAMERA_FOV, 0.01, 100),
                CameraConfig(VERIFIER_CAMERA, pose, 128, 128, CAMERA_FOV, 0.01, 100)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at([0.6, 0.7, 0.6], [0.0, 0.0, 0.1])
        return CameraConfig("render_camera", pose, 512, 512, 1, 0.01, 100)

    def _load_lighting(self, options: dict) -> None:
        self.scene.set_ambient_light([_AMBIENT] * 3)
        self.scene.add_directional_light(list(_KEY_LIGHT), [1, 1, 1], shadow=self.enable_shadow, shadow_scale=5,
                                         shadow_map_size=2048)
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
        b.add_box_visual(half_size=[0.01, 2.0, 1.5],
                         material=sapien.render.RenderMaterial(base_color=list(_NOMINAL_WALL)))
        b.initial_pose = sapien.Pose(p=[-1.1, 0, 0.4])
        self.back_wall = b.build_kinematic(name="back_wall")
        colors = ([0.9, 0.5, 0.1], [0.6, 0.2, 0.8], [0.1, 0.7, 0.7], [0.9, 0.9, 0.2])
        self.distractors = [_visual_actor(self.scene, f"distractor_{i}", shape, 0.025, c) for i, (shape, c) in
                            enumerate(zip(("box", "ball", "cylinder", "capsule"), colors))]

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
                self._ever = {k: torch.zeros(self.num_envs, dtype=torch.bool)
                              for k in ("ever_grasped", "ever_consecutive_grasp")}
                self._src_start = torch.zeros((self.num_envs, 3))
            self._grasp_streak[env_idx] = 0
            for v in self._ever.values():
                v[env_idx] = False
            self._src_start[env_idx] = p
            self._layout = (src, tgt)
            self._apply_visual_variants()

    def _target_z(self) -> float:
        return 0.0

    # ------------------------------------------------------------------ visual variants
    def _variant_rng(self) -> np.random.Generator:
        seed = int(np.asarray(self._episode_seed).ravel()[0])
        return np.random.default_rng([seed, 0x51A7])

    def _apply_visual_variants(self) -> None:
        v = self.visual_variants
        if not v:
            return
        rng = self._variant_rng()  # one generator, kinds drawn in a fixed order
        if "light" in v:
            self._vary_lights(rng, v["light"])
        if "tabletex" in v:
            self._vary_table(rng, v["tabletex"])
        if "bg" in v:
            self._vary_background(rng, v["bg"])
        if "distract" in v:
            self._place_distractors(rng, int(v["distract"]))
        if "pcam" in v:
            self._move_cameras(rng, v["pcam"])

    def _vary_lights(self, rng, s: float) -> None:
        scale = max(0.05, 1.0 + s * rng.uniform(-0.6, 0.6))
        tint = 1.0 + s * rng.uniform(-0.15, 0.15, size=3)
        turn, tilt = s * rng.uniform(-np.pi, np.pi), s * rng.uniform(-0.4, 0.4)
        key = np.asarray(_KEY_LIGHT, np.float64)
        az, el = np.arctan2(key[1], key[0]) + turn, np.arctan2(key[2], np.linalg.norm(key[:2])) + tilt
        el = float(np.clip(el, -1.45, -0.15))
        key_dir = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        for sub in self.scene.sub_scenes:
            sub.render_system.ambient_light = [float(_AMBIENT * scale)] * 3
            lights = [c for e in sub.entities for c in e.components
                      if isinstance(c, sapien.render.RenderDirectionalLightComponent)]
            for i, light in enumerate(lights):
                light.color = (np.ones(3) * scale * tint).astype(np.float32).tolist()
                if i == 0:
                    # NOTE: entity_pose, what the deprecated component .pose meant (sapien 3.0 warns on .pose)
                    light.entity_pose = sapien.Pose(light.entity_pose.p, _quat_from_x(key_dir))

    def _vary_table(self, rng, s: float) -> None:
        textured = [m for m in _shape_materials(self.table_scene.table) if m.base_color_texture is not None]
        wood = np.array([0.55, 0.42, 0.30])
        base = (1 - s) * wood + s * _vivid(rng)
        tex = sapien.render.RenderTexture2D(_stripes(rng, base, 0.5 * s), "R8G8B8A8Unorm", srgb=True)
        for m in textured:
            m.base_color_texture = tex

    def _vary_background(self, rng, s: float) -> None:
        for actor, nominal in ((self.back_wall, _NOMINAL_WALL),
                               (self.table_scene.ground, _NOMINAL_FLOOR)):
            color = (1 - s) * np.asarray(nominal[:3]) + s * _vivid(rng)
            for m in _shape_materials(actor):
                m.base_color = _rgba(color)
                if actor is self.table_scene.ground:
                    m.base_color_texture = None

    def _place_distractors(self, rng, n: int) -> None:
        src, tgt = self._layout
        placed: list[np.ndarray] = []
        for i, actor in enumerate(self.distractors):
            if i >= n:
                actor.set_pose(sapien.Pose(p=list(_PARK)))
                continue
            for _ in range(50):  # rejection: away from the source, the target and each other
                xy = np.array([rng.uniform(-0.2, 0.15), rng.uniform(-0.3, 0.3)])
                far = [np.linalg.norm(xy - src[0]), np.linalg.norm(xy - tgt[0]) - self.target_xy_radius]
                far += [np.linalg.norm(xy - q) for q in placed]
                if min(far) >= 0.08:
                    break
            placed.append(xy)
            yaw = rng.uniform(-np.pi, np.pi)
            actor.set_pose(sapien.Pose(p=[float(xy[0]), float(xy[1]), 0.025],
                                       q=[np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]))
            for m in _shape_materials(actor):
                m.base_color = _rgba(rng.uniform(0.05, 0.95, size=3))

    def _move_cameras(self, rng, s: float) -> None:
        from eve_gym.tasks.shifts import _axis_angle_quat, _quat_mul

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
            obs = dict(is_grasped=info["is_grasped"], tcp_pose=self.agent.tcp_pose.raw_pose, goal_pos=goal,
                       obj_pose=self.source.pose.raw_pose, tcp_to_obj_pos=self.source.pose.p - self.agent.tcp_pose.p,
                       obj_to_goal_pos=goal - self.source.pose.p)
        return obs

    def _get_obs_with_sensor_data(self, info: dict, apply_texture_transforms: bool = True) -> dict:
        """Only the policy camera is rendered for observations (the verifier camera on demand)."""
        for obj in self._hidden_objects:
            obj.hide_visual()
        self.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        cam = self._sensors[POLICY_CAMERA]
        cam.capture()
        tex = self.obs_mode_struct.visual
        data = cam.get_obs(rgb=tex.rgb, depth=tex.depth, position=tex.position, segmentation=tex.segmentation,
                           normal=tex.normal, albedo=tex.albedo, apply_texture_transforms=apply_texture_transforms)
        return dict(agent=self._get_obs_agent(), extra=self._get_obs_extra(info),
                    sensor_param={POLICY_CAMERA: cam.get_params()}, sensor_data={POLICY_CAMERA: data})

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
            self._ever = {k: torch.zeros(self.num_envs, dtype=torch.bool)
                          for k in ("ever_grasped", "ever_consecutive_grasp")}
            self._src_start = src.clone()
        self._grasp_streak = torch.where(grasped, self._grasp_streak + 1, torch.zeros_like(self._grasp_streak))
        streak = self._grasp_streak >= _GRASP_STREAK
        self._ever["ever_grasped"] |= grasped
        self._ever["ever_consecutive_grasp"] |= streak
        moved = torch.linalg.norm(src[:, :2] - self._src_start[:, :2], dim=1) > 0.03
        return {"success": released, "src_on_target": src_on_target, "is_src_obj_grasped": grasped,
                "consecutive_grasp": streak, "moved_correct_obj": moved, "is_grasped": grasped,
                "ever_grasped": self._ever["ever_grasped"].clone(),
                "ever_consecutive_grasp": self._ever["ever_consecutive_grasp"].clone(),
                "instruction": self.get_language_instruction()}

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        reach = 1 - torch.tanh(5 * torch.linalg.norm(self.source.pose.p - self.agent.tcp_pose.p, dim=1))
        grasped = info["is_grasped"].float()
        place = 1 - torch.tanh(5 * torch.linalg.norm(self._place_point() - self.source.pose.p, dim=1))
        reward = reach + grasped + place * grasped + 2 * place * (1 - grasped) * info["moved_correct_obj"].float()
        reward[info["success"]] = 5.0
        return reward

    def compute_normalized_dense_reward(self, obs: Any, action: torch.Tensor, info: dict):
        return self.compute_dense_reward(obs=obs, action=action, info=info) / 5.0


def _check_variants(v: dict) -> dict:
    out = {}
    for k, s in dict(v).items():
        if k not in VISUAL_KINDS:
            raise ValueError(f"visual_variants: unknown kind {k!r}; known: {list(VISUAL_KINDS)}")
        s = float(s)
        if not np.isfinite(s) or s < 0:
            raise ValueError(f"visual_variants[{k!r}] must be finite and >= 0, got {s!r}")
        if k in ("tabletex", "bg") and s > 1:
            raise ValueError(f"visual_variants[{k!r}] is a blend strength in [0, 1], got {s!r}")
        if k == "distract" and (s != int(s) or s > MAX_DISTRACTORS):
            raise ValueError(f"visual_variants['distract'] must be an integer in [0, {MAX_DISTRACTORS}], got {s!r}")
        out[k] = s
    return out


# ---------------------------------------------------------------------- the tasks
def _kinematic(scene, name: str, builder_fn, color) -> Any:
    b = scene.create_actor_builder()
    builder_fn(b, sapien.render.RenderMaterial(base_color=_rgba(color)))
    b.initial_pose = sapien.Pose(p=[0, 0, 0.1])
    return b.build_kinematic(name=name)


@register_env("PutCubeOnPlate-v1", max_episode_steps=160)
class PutCubeOnPlateEnv(SimplerTabletopEnv):
    """SimplerEnv's "put carrot on plate", with a 4 cm red cube and a plate of radius 8 cm."""

    instruction = "put the red cube on the plate"
    plate_radius, plate_half = 0.08, 0.006
    target_xy_radius, target_top, source_half = 0.08, 0.006, 0.02

    def _build_objects(self) -> None:
        from mani_skill.utils.building import actors

        self.source = actors.build_cube(self.scene, half_size=self.source_half, color=[0.85, 0.1, 0.1, 1],
                                        name="cube", initial_pose=sapien.Pose(p=[0, 0, 0.02]))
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
        from mani_skill.utils.building import actors

        self.source = actors.build_sphere(self.scene, radius=self.source_half, color=[0.1, 0.25, 0.9, 1],
                                          name="ball", initial_pose=sapien.Pose(p=[0, 0, 0.02]))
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

    instruction = "stack the green block on the yellow block"
    target_xy_radius, target_top, source_half, clearance = 0.015 * np.sqrt(2), 0.015, 0.015, 0.04

    def _build_objects(self) -> None:
        from mani_skill.utils.building import actors

        self.source = actors.build_cube(self.scene, half_size=0.015, color=[0.1, 0.7, 0.2, 1], name="green_cube",
                                        initial_pose=sapien.Pose(p=[0, 0, 0.015]))
        self.target = actors.build_cube(self.scene, half_size=0.015, color=[0.95, 0.85, 0.1, 1],
                                        name="yellow_cube", initial_pose=sapien.Pose(p=[0.1, 0, 0.015]))

    def _target_z(self) -> float:
        return 0.015


SIMPLER_IDS = ("PutCubeOnPlate-v1", "PutSphereInBasket-v1", "StackGreenOnYellow-v1")
_CLASSES = {"PutCubeOnPlate-v1": PutCubeOnPlateEnv, "PutSphereInBasket-v1": PutSphereInBasketEnv,
            "StackGreenOnYellow-v1": StackGreenOnYellowEnv}


def pixel_id(env_id: str) -> str:
    """``"PutCubeOnPlate-v1"`` -> ``"PutCubeOnPlatePixels-v1"``, the same task observed as flat pixels."""
    name, _, version = env_id.rpartition("-v")
    return f"{name}Pixels-v{version}"


PIXEL_IDS = tuple(pixel_id(i) for i in SIMPLER_IDS)
for _id, _cls in list(_CLASSES.items()):
    _pix = type(_cls.__name__.replace("Env", "PixelsEnv"), (_cls,), {
        "flat_pixels": True, "__module__": __name__,
        "__doc__": f"{_id} observed as flat pixels (policy camera + proprioception; see SimplerTabletopEnv)."})
    register_env(pixel_id(_id), max_episode_steps=160)(_pix)
    globals()[_pix.__name__] = _pix


# ---------------------------------------------------------------------- expert
GAIN_M_PER_STEP = 0.0392
"""Realised TCP motion per control step for a unit ``pd_ee_delta_pos`` command (FINDINGS: 0.392 x 0.1 m)."""


def expert_action(tcp: np.ndarray, obj: np.ndarray, place: np.ndarray, grasped: bool, half: float,
                  clearance: float, *, gain: float = 0.4) -> tuple[np.ndarray, str]:
    """One ``pd_ee_delta_pos`` action (4,) of the scripted pick-and-place expert, and its phase.

    The phase machine is the oracle's (:func:`eve_gym.tasks.adapters._pick_then` with release and
    clearance): above the object, down, close, carry above the place point, lower, open, retreat.
    The arm moves toward the phase's target with a proportional step (``gain`` of the remaining
    distance per step, at most the controller's 0.1 m command). Hysteresis keeps a lowering phase
    (``descend``, ``align``) going for xy errors up to 2-2.5 cm once below the approach height.
    """
    state = {"tcp": np.asarray(tcp, np.float64), "obj": np.asarray(obj, np.float64), "half_size": half,
             "is_grasped": bool(grasped)}
    place = np.asarray(place, np.float64)
    target, grip, phase = _pick_then(state, place, release=True, clearance=clearance)
    # hysteresis: once lowering (below the approach height), a 1-2.5 cm xy error keeps lowering toward
    # the point instead of climbing back (the phase machine alone flips between the two for ever)
    tcp, obj = state["tcp"], state["obj"]
    if (phase == "carry" and np.linalg.norm(obj[:2] - place[:2]) < 0.025
            and obj[2] < place[2] + clearance - 0.005):
        target, phase = place.copy(), "align"
    elif (phase == "pre-grasp" and np.linalg.norm(tcp[:2] - obj[:2]) < 0.02
          and tcp[2] < obj[2] + 2.5 * half - 0.005):
        target, phase = obj.copy(), "descend"
    a = np.zeros(4, np.float32)
    a[:3] = np.clip(gain * (target - state["tcp"]) / GAIN_M_PER_STEP, -1.0, 1.0)
    a[3] = 1.0 if grip is None else float(grip)
    return a, phase


def _privileged(u) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    tcp = u.agent.tcp.pose.p[0].cpu().numpy()
    obj = u.source.pose.p[0].cpu().numpy()
    place = u._place_point()[0].cpu().numpy()
    grasped = bool(u.agent.is_grasping(u.source)[0])
    return tcp, obj, place, grasped


def run_expert_episode(env, seed: int, horizon: int) -> dict:
    """Runs the expert on a (ManiSkill, pd_ee_delta_pos) env from ``reset(seed)``; returns outcome flags."""
    env.reset(seed=seed)
    u = env.unwrapped
    out = {"success_once": False, "success_at_end": False, "ever_grasped": False, "steps": 0}
    for t in range(horizon):
        tcp, obj, place, grasped = _privileged(u)
        a, _ = expert_action(tcp, obj, place, grasped, u.source_half, u.clearance)
        *_, term, trunc, info = env.step(torch.as_tensor(a)[None])
        out["success_once"] |= bool(info["success"][0])
        out["ever_grasped"] |= bool(info["ever_grasped"][0])
        out["steps"] = t + 1
        if bool(torch.as_tensor(term).any() or torch.as_tensor(trunc).any()):
            break
    out["success_at_end"] = bool(info["success"][0])
    return out


class ScriptedChunkPolicy:
    """The scripted expert as a :class:`~eve_gym.policies.base.ChunkPolicy` over the 42-D state obs.

    Reads tcp, object, place point and ``is_grasped`` from the newest observation, rolls the expert
    forward ``chunk_size`` rows on a kinematic model (the TCP moves :data:`GAIN_M_PER_STEP` per unit
    command). Candidate 0 is the expert's chunk; candidates 1..K-1 add N(0, ``noise_std``) to the
    motion dims (so a monitor and the verifiers have a spread to look at). Not a generative model:
    ``guided_sample`` moves the expert's chunk toward the reference by ``w / (1 + w)``.
    Loaded by ``eve_gym.load_policy("scripted:<task id>")``.
    """

    def __init__(self, env_id: str, *, chunk_size: int = 8, n_action_steps: int = 4, noise_std: float = 0.2) -> None:
        from eve_gym.policies.base import PolicyMetadata

        if env_id not in _CLASSES:
            raise KeyError(f"no scripted expert for {env_id!r}; known: {sorted(_CLASSES)}")
        cls = _CLASSES[env_id]
        self.half, self.clearance, self.noise_std = float(cls.source_half), float(cls.clearance), float(noise_std)
        self.metadata = PolicyMetadata(chunk_size=chunk_size, n_action_steps=n_action_steps, n_obs_steps=1,
                                       action_offset=0, action_dim=4, obs_dim=42, control_mode="pd_ee_delta_pos",
                                       env_id=env_id, action_low=(-1.0,) * 4, action_high=(1.0,) * 4,
                                       gripper_index=-1)
        self.card = {"type": "scripted", "env_id": env_id}
        self.checkpoint_dir = None

    def set_sampling(self, **options) -> None:
        raise ValueError(f"the scripted expert has no sampling options, got {sorted(options)}")

    def _chunk(self, obs: np.ndarray) -> np.ndarray:
        grasped, tcp, place, obj = obs[18] > 0.5, obs[19:22].copy(), obs[26:29], obs[29:32]
        rows = []
        for _ in range(self.metadata.chunk_size):
            a, _ = expert_action(tcp, obj, place, grasped, self.half, self.clearance)
            rows.append(a)
            tcp = tcp + GAIN_M_PER_STEP * a[:3]
            if grasped:
                obj = obj + GAIN_M_PER_STEP * a[:3]
        return np.stack(rows)

    def sample(self, obs_history: torch.Tensor, num_samples: int = 1, *, generator=None, noise=None) -> torch.Tensor:
        obs = torch.as_tensor(obs_history).float()
        if obs.ndim != 3 or obs.shape[-1] != 42:
            raise ValueError(f"`obs_history` must be (B, O, 42) state observations, got {tuple(obs.shape)}")
        base = torch.as_tensor(np.stack([self._chunk(o[-1].numpy()) for o in obs]))  # (B, H, 4)
        out = base[:, None].repeat(1, num_samples, 1, 1)
        if num_samples > 1 and self.noise_std > 0:
            eps = torch.randn(out[:, 1:, :, :3].shape, generator=generator) * self.noise_std
            out[:, 1:, :, :3] = (out[:, 1:, :, :3] + eps).clamp(-1, 1)
        return out.float()

    def guided_sample(self, obs_history, reference, *, guidance_scale: float, guidance_steps=None, mask=None,
                      generator=None, noise=None):
        from eve_gym.policies.base import GuidedSampleOutput

        nominal = self.sample(obs_history, 1)[:, 0]
        ref = torch.as_tensor(reference).float()
        w = float(guidance_scale) / (1.0 + float(guidance_scale))
        m = torch.ones_like(ref) if mask is None else torch.as_tensor(mask).float()
        actions = nominal + w * m * (ref - nominal)
        return GuidedSampleOutput(actions=actions, max_abs=actions.abs().amax(dim=(1, 2)))


def scripted_policy(env_id: str, **kwargs) -> ScriptedChunkPolicy:
    """``load_policy("scripted:<env id>")``: the scripted expert of a SimplerEnv-style task."""
    return ScriptedChunkPolicy(env_id.partition("@")[0], **kwargs)


# ---------------------------------------------------------------------- demos
def generate_simpler_demos(env_id: str, num: int, out="demos", *, obs_mode: str = "state", seed_offset: int = 0,
                           max_tries: int | None = None, horizon: int = 160):
    """Records ``num`` successful expert episodes (``pd_ee_delta_pos``) with ManiSkill's ``RecordEpisode``.

    ``obs_mode="state"`` writes ``trajectory.state.pd_ee_delta_pos.physx_cpu.h5`` (what eve-train reads);
    ``"rgb"`` writes ``trajectory.rgb.pd_ee_delta_pos.physx_cpu.h5``, whose observations hold the policy
    camera's uint8 image (``obs/sensor_data/policy_camera/rgb``), qpos, qvel and tcp_pose. Both under
    ``<out>/<env_id>/motionplanning/`` (the layout of :mod:`eve_gym.policies.demos`). An existing file is kept.

    Raises:
        RuntimeError: fewer than ``num`` successes within ``max_tries`` seeds (default 3 num); the
            successful ones are still saved.
    """
    from eve_gym.policies.demos import record_scripted_demos

    if env_id not in _CLASSES:
        raise KeyError(f"{env_id!r} is not a SimplerEnv-style task; known: {sorted(_CLASSES)}")
    return record_scripted_demos(env_id, out, lambda env, seed: run_expert_episode(env, seed, horizon)["success_once"],
                                 num=num, obs_mode=obs_mode, control_mode="pd_ee_delta_pos",
                                 source_desc="eve_gym.tasks.simpler.expert_action", seed_offset=seed_offset,
                                 max_tries=max_tries, max_episode_steps=horizon)


# ---------------------------------------------------------------------- task adapters
def _simpler_oracle(cls):
    def oracle(state: dict):
        return _pick_then(state, state["place"], release=True, clearance=cls.clearance)
    return oracle


def _simpler_extra(env, b: int) -> dict:
    return {"place": env._place_point()[b].cpu().numpy().astype(np.float64)}


for _id, _cls, _obj, _goal, _radius in (
        ("PutCubeOnPlate-v1", PutCubeOnPlateEnv, "red cube", "plate", 0.08),
        ("PutSphereInBasket-v1", PutSphereInBasketEnv, "blue ball", "yellow basket", 0.06),
        ("StackGreenOnYellow-v1", StackGreenOnYellowEnv, "green block", "yellow block", 0.04)):
    for _task_id in (_id, pixel_id(_id)):
        register_task(TaskAdapter(_task_id, _cls.instruction, "place", 160, "source", "target",
                                  camera=VERIFIER_CAMERA, goal_radius=_radius, oracle=_simpler_oracle(_cls),
                                  extra_state=_simpler_extra, object_name=_obj, goal_name=_goal))
