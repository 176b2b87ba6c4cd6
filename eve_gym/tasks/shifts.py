"""Distribution-shift variants of the tasks, deterministic by seed.

A shift is written after the task id: ``"PickCube-v1@qpos0.2"``. Several combine with ``+``:
``"PushCube-v1@qpos0.1+anoise0.3"``. Known shifts:

| token | what changes | how |
|---|---|---|
| ``qpos<s>`` | initial joint noise (default 0.02) | env kwarg ``robot_init_qpos_noise=s`` |
| ``anoise<s>`` | Gaussian action noise, std s (normalised units) | :class:`ActionPerturbation` |
| ``delay<n>`` | actions executed n control steps late | :class:`ActionPerturbation` |
| ``table<dz>`` | table and all on it dz m higher relative to the robot (dz < 0: lower) | :class:`SceneShift` |
| ``size<s>`` | object edge times s (PickCube, PushCube, PullCube) | registered ``"PickCube-size1.5-v1"`` |
| ``mass<s>`` | object mass and inertia times s | :class:`SceneShift` |
| ``fric<f>`` | object friction coefficient (static and dynamic) set to f (default 0.3) | :class:`SceneShift` |
| ``goal<d>`` | goal marker moved d metres in a random horizontal direction (goal-marker tasks) | :class:`SceneShift` |
| ``cam<s>`` | verifier camera moved by N(0, s) metres per axis and turned N(0, s) radians | :class:`SceneShift` |
| ``basexy<s>`` | Fetch base spawn noise U(-s, s) m on x and y (default 0.1) | env kwarg ``base_xy_noise`` |
| ``baseyaw<s>`` | Fetch base spawn noise U(-s, s) rad on yaw (default 0.3) | env kwarg ``base_yaw_noise`` |
| ``ddamp<s>`` | Fetch drawer joint damping times s (default 5 N s/m) | env kwarg ``drawer_damping_scale`` |
| ``light``, ``tabletex``, ``bg``, ``distract``, ``pcam`` | SimplerEnv-style visual variants | ``visual_variants`` |

The names are parsed by :func:`eve_gym.tasks.registry.parse_shift` (and :func:`~eve_gym.tasks.registry.env_kwargs`,
re-exported here), which import no simulator; this module applies them to a built env.

``basexy``, ``baseyaw`` and ``ddamp`` apply to the Fetch subtasks only
(:mod:`eve_gym.tasks.fetch_home`).
The last row (lighting, table texture, background, distractors, policy camera pose) applies to the
SimplerEnv-style tasks only; :mod:`eve_gym.tasks.simpler_variants` documents each.

Every random draw comes from a generator seeded by ``reset(seed=...)``, so every arm of a paired
evaluation sees the same noise, goal displacement and camera for the same episode. ``cam`` changes
only what camera-based verifiers see (the shipped policies observe state); the projection of paths
uses the jittered camera's own parameters, so drawn paths stay registered to the image.
"""
from __future__ import annotations

import gymnasium as gym
import mani_skill.envs  # noqa: F401
import numpy as np
import sapien
import torch
from mani_skill.utils.registration import REGISTERED_ENVS, register_env
from mani_skill.utils.structs.pose import Pose

from eve_gym.tasks.perturbation import ActionPerturbation
from eve_gym.tasks.registry import _SCENE_KEYS, env_kwargs, parse_shift, sized_id

__all__ = ["ActionPerturbation", "SceneShift", "parse_shift", "apply_shift", "env_kwargs", "sized_env_id"]

def _axis_angle_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / max(np.linalg.norm(axis), 1e-12)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])  # wxyz, SAPIEN's order


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


class SceneShift(gym.Wrapper):
    """Changes the scene of a ManiSkill3 env after every reset, seeded by the reset seed.

    Applied after the env's own episode initialisation (and after reconfiguration, which rebuilds
    the actors), then the observation and info are recomputed, so the policy's first observation
    already sees the shifted scene.

    Args:
        env: a ManiSkill3 env (B = 1 or more: goal offsets are drawn per sub-scene, the camera
            jitter once per reset).
        target: attribute of the unwrapped env holding the manipulated object (``"cube"``).
        goal: attribute of the goal marker, or None.
        camera: the sensor to jitter.
        table_height: the table, and everything on it, this many metres higher relative to the
            robot (the robot base is moved down by this much).
        mass_scale: the object's mass and inertia times this.
        friction: the object's static and dynamic friction coefficient (PhysX averages it with the
            contact partner's: the gripper pads are 2.0, the table 0.3 by default).
        goal_offset: the goal marker moved this far in a random horizontal direction; only for
            kinematic goal markers (a goal that is itself an object, as in StackCube, is refused).
        camera_jitter: std of the camera's displacement (metres, per axis) and of its turn (radians).

    Example:
        >>> from eve_gym.envs import make_env
        >>> env = SceneShift(make_env("PickCube-v1", max_episode_steps=10), target="cube", goal="goal_site",
        ...                  table_height=0.05)
        >>> _ = env.reset(seed=0)
        >>> round(float(env.unwrapped.agent.robot.pose.p[0, 2]), 3)
        -0.05
    """

    def __init__(self, env: gym.Env, *, target: str, goal: str | None = None, camera: str = "base_camera",
                 table_height: float = 0.0, mass_scale: float = 1.0, friction: float | None = None,
                 goal_offset: float = 0.0, camera_jitter: float = 0.0) -> None:
        super().__init__(env)
        if mass_scale <= 0 or goal_offset < 0 or camera_jitter < 0 or (friction is not None and friction < 0):
            raise ValueError("SceneShift: mass_scale must be > 0; goal_offset, camera_jitter, friction >= 0")
        self.target, self.goal, self.camera = target, goal, camera
        self.table_height, self.mass_scale, self.friction = table_height, mass_scale, friction
        self.goal_offset, self.camera_jitter = goal_offset, camera_jitter
        self.rng = np.random.default_rng(0)
        self._scaled_actor = None
        self._camera_pose0 = None
        self.last: dict = {}
        """What the last reset applied: ``goal_delta`` (B, 3), ``camera_delta`` (B, 6) etc."""

    # ------------------------------------------------------------------ pieces
    def _scale_mass(self, actor) -> None:
        if self.mass_scale == 1.0 or actor is self._scaled_actor:
            return  # the same actors as last episode (no reconfiguration): already scaled
        for body in actor._bodies:
            body.mass = float(body.mass) * self.mass_scale
            body.inertia = np.asarray(body.inertia) * self.mass_scale
        self._scaled_actor = actor

    def _set_friction(self, actor) -> None:
        mat = sapien.physx.PhysxMaterial(self.friction, self.friction, 0.0)
        for body in actor._bodies:
            for shape in body.get_collision_shapes():
                shape.set_physical_material(mat)

    def _move_robot(self, u) -> None:
        raw = u.agent.robot.pose.raw_pose.clone()
        raw[:, 2] -= self.table_height
        u.agent.robot.set_pose(Pose.create(raw))

    def _move_goal(self, u, n: int) -> None:
        actor = getattr(u, self.goal)
        if actor.px_body_type == "dynamic":
            raise ValueError(f"goal{self.goal_offset:g}: the goal {self.goal!r} of {u.spec.id} is an object, "
                             "not a marker; goal offsets apply to goal-marker tasks only")
        theta = self.rng.uniform(0, 2 * np.pi, size=n)
        delta = np.zeros((n, 3), np.float32)
        delta[:, 0], delta[:, 1] = self.goal_offset * np.cos(theta), self.goal_offset * np.sin(theta)
        raw = actor.pose.raw_pose.clone()
        raw[:, :3] += torch.as_tensor(delta, dtype=raw.dtype)
        actor.set_pose(Pose.create(raw))
        self.last["goal_delta"] = delta

    def _jitter_camera(self, u) -> None:
        sensors = getattr(u, "_sensors", {})
        if self.camera not in sensors:
            raise KeyError(f"cam{self.camera_jitter:g}: camera {self.camera!r} not among {sorted(sensors)}")
        cam = sensors[self.camera].camera
        if self._camera_pose0 is None or self._camera_pose0[0] is not cam:
            self._camera_pose0 = (cam, cam.get_local_pose().raw_pose[0].cpu().numpy().astype(np.float64))
        p0, q0 = self._camera_pose0[1][:3], self._camera_pose0[1][3:]
        dp = self.rng.normal(0.0, self.camera_jitter, size=3)
        axis = self.rng.normal(size=3)
        angle = float(self.rng.normal(0.0, self.camera_jitter))
        q = _quat_mul(_axis_angle_quat(axis, angle), q0)
        cam.set_local_pose(sapien.Pose(p=(p0 + dp).astype(np.float32), q=(q / np.linalg.norm(q)).astype(np.float32)))
        self.last["camera_delta"] = np.concatenate([dp, [angle], axis / np.linalg.norm(axis)])[None]

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(int(np.asarray(seed).ravel()[0]) + 7919)
        obs, info = self.env.reset(seed=seed, options=options)
        u = self.env.unwrapped
        actor = getattr(u, self.target)
        n = int(actor.pose.p.shape[0])
        self.last = {}
        if self.mass_scale != 1.0:
            self._scale_mass(actor)
        if self.friction is not None:
            self._set_friction(actor)
        if self.table_height:
            self._move_robot(u)
        if self.goal_offset:
            if self.goal is None:
                raise ValueError(f"goal{self.goal_offset:g}: task {u.spec.id} has no goal marker")
            self._move_goal(u, n)
        if self.camera_jitter:
            self._jitter_camera(u)
        if self.table_height or self.goal_offset:
            if getattr(u, "gpu_sim_enabled", False):
                u.scene._gpu_apply_all()
                u.scene._gpu_fetch_all()
            obs = u.get_obs()
            info = {**info, **u.get_info()}
        return obs, info


def sized_env_id(env_id: str, scale: float) -> str:
    """Registers (once) and returns the id of ``env_id`` with its object scaled by ``scale``.

    Supported: ManiSkill3's PickCube, PushCube and PullCube (their cube size is one attribute,
    ``cube_half_size``, read when the scene is built and when the cube is placed).

    Example:
        >>> sized_env_id("PickCube-v1", 1.5)
        'PickCube-size1.5-v1'
    """

    uid = sized_id(env_id, scale)  # raises ValueError where size<s> does not apply
    if uid in REGISTERED_ENVS:
        return uid
    spec = REGISTERED_ENVS[env_id]
    base_cls = spec.cls

    def _load_scene(self, options):
        if not hasattr(self, "_eve_half_size"):
            self._eve_half_size = float(self.cube_half_size) * scale
        self.cube_half_size = self._eve_half_size
        base_cls._load_scene(self, options)

    cls = type(base_cls.__name__.replace("Env", "") + f"Size{scale:g}Env".replace(".", "_"), (base_cls,),
               {"_load_scene": _load_scene, "__module__": __name__,
                "__doc__": f"{env_id} with its cube scaled by {scale:g} (eve_gym distribution shift)."})
    register_env(uid, max_episode_steps=spec.max_episode_steps,
                 asset_download_ids=list(spec.asset_download_ids or []))(cls)
    return uid


def apply_shift(env: gym.Env, shift: dict, task=None) -> gym.Env:
    """Wraps ``env`` with the wrapper-level parts of ``shift`` (kwarg parts go to ``gym.make``).

    ``task`` (a :class:`~eve_gym.tasks.registry.TaskAdapter`) names the object, goal and camera that
    scene shifts act on; it is required when ``shift`` has any.
    """
    scene = {k: shift[k] for k in _SCENE_KEYS if k in shift}
    if scene:
        if task is None:
            raise ValueError(f"scene shifts {sorted(scene)} need the task adapter (object, goal, camera)")
        env = SceneShift(env, target=task.target, goal=task.goal, camera=task.camera, **scene)
    if shift.get("action_noise", 0) or shift.get("action_delay", 0):
        env = ActionPerturbation(env, noise_std=shift.get("action_noise", 0.0), delay=shift.get("action_delay", 0))
    return env
