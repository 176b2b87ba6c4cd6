"""Task adapters: what eve_gym must know about a task beyond its Gymnasium interface.

A :class:`TaskAdapter` names the language instruction, the MS-HAB subtask used to label episodes,
the target object and goal (for the oracle and for goal marking), the camera the verifiers see, and
the horizon, which is always set explicitly (the registered 50 steps are shorter than the demos).
It builds the :class:`~eve_gym.verifiers.base.VerifierInput` of one env at an intervention
(rendering the camera on demand) and the phase-aware targets that :class:`OracleVerifier` scores
against. Tasks are addressed as ``"<env id>"`` or ``"<env id>@<shift>"`` (see
:mod:`eve_gym.tasks.shifts`), e.g. ``"PickCube-v1@qpos0.2"``.
"""
from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from eve_gym.verifiers.base import VerifierInput

__all__ = ["CONTEXT_SUFFIX", "TaskAdapter", "TASKS", "get_task", "make_task_env", "register_task", "render_view"]

logger = logging.getLogger(__name__)


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def _half_size(env) -> float:
    """The task object's half edge length or radius (``size<s>`` shifts change it; 0.02 m by default)."""
    h = getattr(env, "cube_half_size", getattr(env, "radius", 0.02))
    return float(_np(h).ravel()[0])


def _pos(actor, b: int) -> np.ndarray:
    return _np(actor.pose.p[b]).astype(np.float64)


@dataclass(frozen=True)
class TaskAdapter:
    """Static description of one task plus the functions that read its privileged state.

    Attributes:
        env_id: the ManiSkill3 id to build.
        instruction: the language instruction given to VLM verifiers.
        subtask: MS-HAB subtask for failure labels ("pick", "place", "open", "close").
        horizon: max_episode_steps used everywhere (demos run longer than the registered 50).
        target: attribute name of the object on the unwrapped env (``env.cube``...).
        goal: attribute name of the goal actor, or None.
        camera: sensor the verifiers see.
        goal_radius: distance at which the object counts as at the goal (MS-HAB's obj_at_goal).
        oracle: (state dict) -> (target position (3,), gripper command +1 open / -1 closed / None,
            phase name): the phase-aware waypoint the oracle scores paths against.
        extra_state: (unwrapped env, b) -> extra privileged entries.
        env_kwargs: passed to ``gym.make``.
    """

    env_id: str
    instruction: str
    subtask: str
    horizon: int
    target: str
    goal: str | None
    camera: str = "base_camera"
    goal_radius: float = 0.025
    oracle: Callable[[dict], tuple[np.ndarray, float | None, str]] | None = None
    extra_state: Callable[[Any, int], dict] | None = None
    env_kwargs: dict = field(default_factory=dict)
    articulation: bool = False
    """The task has an articulated target whose joint state the env's ``evaluate()`` reports."""
    object_name: str | None = None
    """What the instruction calls ``target`` ("red cube"); named objects are kept in the verifier
    view and their visibility is measured (None: the instruction names no single object)."""
    goal_name: str | None = None
    """What the instruction calls the goal ("green goal point"); drawn as a marker when the scene
    does not show it (``goal_hidden``)."""
    goal_hidden: bool = False
    """The goal actor is hidden from sensor cameras (ManiSkill's ``_hidden_objects``), so the
    verifier image draws it."""

    # -------------------------------------------------------------- state
    def goal_pos(self, env, b: int) -> np.ndarray | None:
        if self.goal is None:
            return None
        return _pos(getattr(env, self.goal), b)

    def state(self, env, b: int) -> dict[str, Any]:
        """Privileged state of env ``b`` (the oracle's only input besides the candidates)."""
        tgt = getattr(env, self.target)
        qpos = _np(env.agent.robot.get_qpos()[b])
        s = {"tcp": _np(env.agent.tcp.pose.p[b]).astype(np.float64), "obj": _pos(tgt, b),
             "gripper_open": bool(qpos[-1] > 0.03),
             "obj_quat": _np(tgt.pose.q[b]), "goal": self.goal_pos(env, b),
             "is_grasped": bool(_np(env.agent.is_grasping(tgt))[b]), "half_size": _half_size(env),
             "task": self.env_id}
        if self.extra_state is not None:
            s.update(self.extra_state(env, b))
        return s

    def progress(self, env) -> torch.Tensor:
        """(B,) task progress, higher is better: minus the object's distance to its goal (or TCP-object)."""
        tgt = getattr(env, self.target)
        if self.goal is not None:
            return -torch.linalg.norm(tgt.pose.p - getattr(env, self.goal).pose.p, dim=-1)
        return -torch.linalg.norm(env.agent.tcp.pose.p - tgt.pose.p, dim=-1)

    def signals(self):
        """MS-HAB per-step signals for :class:`~eve_gym.wrappers.EpisodeOutcome`."""
        from eve_gym.tasks.signals import EventSignals

        return EventSignals(target=self.target, goal=self.goal, goal_radius=self.goal_radius,
                            articulation=self.articulation)

    # -------------------------------------------------------------- verifier input
    def landmarks(self, env, b: int) -> dict[str, dict[str, Any]]:
        """The objects and goal the instruction names: name -> {"pos": (3,) world, "radius": m,
        "kind": "object" | "goal", "drawn": whether the verifier image must draw it}."""
        out: dict[str, dict[str, Any]] = {}
        if self.object_name is not None:
            out[self.object_name] = {"pos": _pos(getattr(env, self.target), b), "radius": _half_size(env),
                                     "kind": "object", "drawn": False}
        if self.goal_name is not None and self.goal is not None:
            out[self.goal_name] = {"pos": self.goal_pos(env, b), "radius": 0.0, "kind": "goal",
                                   "drawn": self.goal_hidden}
        return out

    def verifier_input(self, env, b: int, info: dict, *, policy, decoder, mapper_factory,
                       step: int | None = None) -> VerifierInput:
        """Everything a verifier may use about env ``b`` now; renders the camera on demand.

        The camera is framed on the gripper, the candidate paths and the named objects
        (:func:`render_view`); ``EVE_VERIFIER_VIEW=sensor`` keeps the sensor camera as configured
        (the view before framing, for comparisons).
        """
        meta = policy.metadata
        tcp_pose = _np(env.agent.tcp.pose.raw_pose[b]).astype(np.float64)
        qpos = _np(env.agent.robot.get_qpos()[b]).astype(np.float64)
        base_pose = _np(env.agent.robot.pose.raw_pose[b]).astype(np.float64)
        chunks = _np(info["eve"]["candidates"]["chunks"][b]).astype(np.float32)
        future = chunks[:, meta.action_offset:]
        paths = np.asarray(decoder(future, tcp_pose, qpos, base_pose), dtype=np.float32)
        marks = self.landmarks(env, b)
        framed = os.environ.get("EVE_VERIFIER_VIEW", "framed") != "sensor"
        focus, level = (self.framing(env, b, tcp_pose[:3], chunks, paths, marks) if framed else (None, "sensor"))
        view = render_view(env, self.camera, b, focus)
        images, cams, depth = {self.camera: view["rgb"]}, {}, {self.camera: view["depth"]}
        if framed:  # the Primitive view: the gripper's reach (5 cm nudges) and the named objects
            reach = [tcp_pose[None, :3] + PRIMITIVE_REACH_M * _BOX]
            reach += [m["pos"][None] + m["radius"] * _BOX for m in marks.values()]
            context = render_view(env, self.camera, b, np.concatenate(reach))
            key = self.camera + CONTEXT_SUFFIX
            images[key], depth[key] = context["rgb"], context["depth"]
            cams[key] = {"intrinsic_cv": context["intrinsic_cv"], "extrinsic_cv": context["extrinsic_cv"]}
        cam = {self.camera: {"intrinsic_cv": view["intrinsic_cv"], "extrinsic_cv": view["extrinsic_cv"]}, **cams}
        return VerifierInput(
            instruction=self.instruction, images=images, camera_params=cam, tcp_pose=tcp_pose,
            control_mode=meta.control_mode, action_low=np.asarray(meta.action_low, np.float32),
            action_high=np.asarray(meta.action_high, np.float32), candidates=chunks, paths=paths,
            gripper_index=meta.gripper_index, goal_pos=self.goal_pos(env, b),
            primitive_mapper=mapper_factory(qpos, base_pose), state=self.state(env, b),
            depth=depth, landmarks=marks,
            meta={"env_idx": b, "task": self.env_id, "step": step, "chunk_size": meta.chunk_size,
                  "action_offset": meta.action_offset, "n_action_steps": meta.n_action_steps,
                  "view": {"framed": framed, "framing": level, "zoom": view["zoom"],
                           "sensor_intrinsic_cv": view["sensor_intrinsic_cv"].round(4).tolist()}})

    def framing(self, env, b: int, tcp: np.ndarray, chunks: np.ndarray, paths: np.ndarray,
                marks: dict[str, dict[str, Any]], *, num_paths: int = 5) -> tuple[np.ndarray | None, str]:
        """World points to frame the verifier view on, and the framing's name.

        Widest first: the gripper, every candidate's path, the named object and goal ("scene");
        without the goal ("object"); the gripper and the ``num_paths`` most diverse paths alone
        ("paths"). The first under which the paths Pivot would draw there
        (:func:`~eve_gym.verifiers.pivot.select_legible`) keep their end markers >= 20 px apart
        (on 512 px) wins (:func:`eve_gym.ops.legibility.choose_framing`).
        """
        from eve_gym.ops.camera import project_points
        from eve_gym.ops.legibility import SEPARATION_GOAL_PX, choose_framing
        from eve_gym.verifiers.pivot import select_diverse, select_legible

        sensor = env._sensors.get(self.camera)
        if sensor is None:
            return None, "sensor"
        params = sensor.get_params()
        e0 = _np(params["extrinsic_cv"][b]).astype(np.float64)
        k0 = _np(params["intrinsic_cv"][b]).astype(np.float64)
        size = min(int(sensor.camera.get_width()), int(sensor.camera.get_height()))
        base = [tcp[None], paths.reshape(-1, 3)]
        boxes = {k: m["pos"][None] + m["radius"] * _BOX for k, m in marks.items()}
        objects = [v for k, v in boxes.items() if marks[k]["kind"] == "object"]
        n, gap = min(num_paths, len(chunks)), SEPARATION_GOAL_PX * size / 512.0

        def select(k: np.ndarray) -> np.ndarray:  # what PivotVerifier draws under intrinsics k
            ends = project_points(np.asarray(paths, np.float64)[:, -1], k, e0)
            return select_legible(chunks, n, ends, min_separation_px=gap)

        drawn = paths[select_diverse(chunks, n)]
        levels = [("scene", np.concatenate(base + list(boxes.values()))), ("object", np.concatenate(base + objects)),
                  ("paths", np.concatenate([tcp[None], drawn.reshape(-1, 3)]))]
        name, focus, _ = choose_framing(e0, k0, paths, levels, size=size, select=select)
        return focus, name

    def with_kwargs(self, **env_kwargs) -> TaskAdapter:
        return dataclasses.replace(self, env_kwargs={**self.env_kwargs, **env_kwargs})


# ---------------------------------------------------------------------- verifier view
CONTEXT_SUFFIX = ":context"
"""``images[camera + CONTEXT_SUFFIX]``: the same camera framed on the gripper's reach and the named
objects (the Primitive verifier's view, when present)."""
PRIMITIVE_REACH_M = 0.06
"""Half size of the box around the gripper that the context view keeps in frame (nudges are 5 cm)."""
_BOX = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
"""Corners of a unit cube: an object of half size r is framed by its 8 corners pos + r * _BOX."""


def render_view(env, camera: str, b: int = 0, focus: np.ndarray | None = None, *, margin: float = 0.12,
                max_zoom: float = 20.0, segmentation: bool = False) -> dict[str, Any]:
    """Renders sensor ``camera`` of sub-scene ``b``, zoomed onto the world points ``focus`` (N, 3).

    The camera keeps its pose; its focal length and principal point are set by
    :func:`eve_gym.ops.legibility.crop_intrinsic` (the points' bounding box fills the frame less
    ``margin`` per side, at most ``max_zoom`` times the sensor's focal length, never wider than
    it), and restored afterwards, so observations and later renders are unchanged. Objects the
    task hides from sensors (``_hidden_objects``) stay hidden. ``focus=None`` renders the sensor
    as configured.

    Returns:
        ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32 camera depth in metres (inf where
        nothing was rendered); ``intrinsic_cv`` (3, 3) and ``extrinsic_cv`` (3, 4) float64 of the
        camera as rendered (read back from the camera); ``zoom`` (focal over the sensor's);
        ``sensor_intrinsic_cv`` (3, 3) the sensor's own K (the view before framing);
        ``segmentation`` (H, W) int per-actor ids when asked.
    """
    from eve_gym.ops.legibility import crop_intrinsic

    sensors = env._sensors
    if camera not in sensors:
        raise KeyError(f"camera {camera!r} not among the env's sensors {sorted(sensors)}")
    sensor = sensors[camera]
    cam = sensor.camera
    params0 = sensor.get_params()
    k0 = _np(params0["intrinsic_cv"][b]).astype(np.float64)
    zoom, changed = 1.0, False
    try:
        if focus is not None:
            size = min(int(cam.get_width()), int(cam.get_height()))
            e0 = _np(params0["extrinsic_cv"][b]).astype(np.float64)
            k, zoom = crop_intrinsic(focus, e0, k0, size=size, margin=margin, max_zoom=max_zoom)
            changed = True
            cam.set_focal_lengths(float(k[0, 0]), float(k[1, 1]))
            cam.set_principal_point(float(k[0, 2]), float(k[1, 2]))
            cam._cached_intrinsic_matrix = None  # NOTE: RenderCamera caches K and misses these setters
        for obj in env._hidden_objects:
            obj.hide_visual()
        env.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        sensor.capture()
        obs = sensor.get_obs(rgb=True, depth=True, position=False, segmentation=segmentation)
        params = sensor.get_params()
        out = {"rgb": _np(obs["rgb"][b]).astype(np.uint8),
               "intrinsic_cv": _np(params["intrinsic_cv"][b]).astype(np.float64),
               "extrinsic_cv": _np(params["extrinsic_cv"][b]).astype(np.float64), "zoom": round(float(zoom), 4),
               "sensor_intrinsic_cv": k0}
        depth = _np(obs["depth"][b][..., 0]).astype(np.float32) / 1000.0  # int16 millimetres
        out["depth"] = np.where(depth > 0, depth, np.inf).astype(np.float32)
        if segmentation:
            out["segmentation"] = _np(obs["segmentation"][b][..., 0]).astype(np.int64)
        return out
    finally:
        if changed:
            cam.set_focal_lengths(float(k0[0, 0]), float(k0[1, 1]))
            cam.set_principal_point(float(k0[0, 2]), float(k0[1, 2]))
            cam._cached_intrinsic_matrix = None


# ---------------------------------------------------------------------- oracle targets
def _pick_then(state: dict, place: np.ndarray, release: bool,
               clearance: float = 0.0) -> tuple[np.ndarray, float | None, str]:
    """Phase machine shared by pick-and-place tasks: pre-grasp above, descend, close, carry, place.

    With ``clearance`` > 0 (a place target that sits on or in something, e.g. a cube to stack on),
    the carry aims ``clearance`` m above the place until the object is over it (xy within 1 cm),
    then ``align`` lowers it straight down: a straight carry drives the held cube into the side of
    the one below (measured on StackCube: steered episodes stuck in "carry" for 20 replans).
    With ``release``, an object at its place is let go (``release``), and once let go the gripper
    backs off upwards (``retreat``) instead of grasping it again.

    Example:
        >>> st = {"tcp": np.zeros(3), "obj": np.zeros(3), "half_size": 0.02, "is_grasped": True}
        >>> target, grip, phase = _pick_then(st, np.array([0.1, 0, 0.04]), release=True, clearance=0.04)
        >>> phase, target.round(2).tolist(), grip
        ('carry', [0.1, 0.0, 0.08], -1.0)
        >>> _pick_then({**st, "obj": np.array([0.1, 0, 0.06])}, np.array([0.1, 0, 0.04]), True, 0.04)[2]
        'align'
        >>> _pick_then({**st, "obj": np.array([0.1, 0, 0.04]), "is_grasped": False},
        ...            np.array([0.1, 0, 0.04]), True, 0.04)[2]
        'retreat'
    """
    tcp, obj, half = state["tcp"], state["obj"], state["half_size"]
    placed = release and np.linalg.norm(obj - place) < 0.01
    if not state["is_grasped"]:
        if placed:
            return place + np.array([0, 0, 3 * half]), 1.0, "retreat"
        xy = np.linalg.norm(tcp[:2] - obj[:2])
        if xy > 0.01:
            return obj + np.array([0, 0, 2.5 * half]), 1.0, "pre-grasp"
        if tcp[2] > obj[2] + 0.005:
            return obj.copy(), 1.0, "descend"
        return obj.copy(), -1.0, "close"
    if placed:
        return place.copy(), 1.0, "release"
    if clearance > 0:
        if np.linalg.norm(obj[:2] - place[:2]) > 0.01:
            return place + np.array([0, 0, clearance]), -1.0, "carry"
        return place.copy(), -1.0, "align"
    return place.copy(), -1.0, "carry"


def _pick_cube_oracle(state: dict):
    return _pick_then(state, state["goal"], release=False)


def _stack_cube_oracle(state: dict):
    above_b = state["cubeB"] + np.array([0, 0, 2 * state["half_size"]])
    return _pick_then(state, above_b, release=True, clearance=2 * state["half_size"])


def _push_oracle(sign: float):
    """Push (+1, toward +x goal) or pull (-1): get behind the cube at its height, then drive it."""
    def oracle(state: dict):
        tcp, obj, goal, half = state["tcp"], state["obj"], state["goal"], state["half_size"]
        d = goal[:2] - obj[:2]
        d = d / max(np.linalg.norm(d), 1e-6)
        behind = obj.copy()
        behind[:2] = obj[:2] - d * (half + 0.03)
        behind[2] = obj[2]
        if np.linalg.norm(tcp[:2] - behind[:2]) > 0.015 and np.dot(tcp[:2] - obj[:2], d) > -half:
            above = behind + np.array([0, 0, 0.06])
            return (above if tcp[2] < obj[2] + 0.04 else behind), -1.0, "reposition"
        target = goal.copy()
        target[:2] = goal[:2] - d * half
        target[2] = obj[2]
        return target, -1.0, "push" if sign > 0 else "pull"
    return oracle


def _place_sphere_oracle(state: dict):
    # the bin actor's origin is its floor block's centre; the ball rests one radius and one floor
    # half-thickness above it (PlaceSphere's success test)
    top = state["goal"] + np.array([0, 0, state["half_size"] + state["bin_floor"]])
    return _pick_then(state, top, release=True)


def _place_sphere_extra(env, b: int) -> dict:
    return {"bin_floor": float(env.block_half_size[0])}


def _stack_extra(env, b: int) -> dict:
    return {"cubeB": _pos(env.cubeB, b)}


TASKS: dict[str, TaskAdapter] = {}


def register_task(task: TaskAdapter) -> TaskAdapter:
    TASKS[task.env_id] = task
    return task


register_task(TaskAdapter("PickCube-v1", "pick up the red cube and move it to the green goal point", "pick", 150,
                          "cube", "goal_site", oracle=_pick_cube_oracle, object_name="red cube",
                          goal_name="green goal point", goal_hidden=True))
register_task(TaskAdapter("StackCube-v1", "pick up the red cube and stack it on top of the green cube", "place",
                          250, "cubeA", "cubeB", oracle=_stack_cube_oracle, extra_state=_stack_extra,
                          object_name="red cube", goal_name="green cube"))
register_task(TaskAdapter("PlaceSphere-v1", "pick up the blue ball and place it in the small bin", "place", 150,
                          "obj", "bin", goal_radius=0.03, oracle=_place_sphere_oracle,
                          extra_state=_place_sphere_extra, object_name="blue ball", goal_name="small bin"))
register_task(TaskAdapter("PushCube-v1", "push the cube into the red and white target region", "place", 100,
                          "obj", "goal_region", goal_radius=0.1, oracle=_push_oracle(1.0),
                          object_name="cube", goal_name="red and white target region"))
register_task(TaskAdapter("PullCube-v1", "pull the cube back into the red and white target region", "place", 100,
                          "obj", "goal_region", goal_radius=0.1, oracle=_push_oracle(-1.0),
                          object_name="cube", goal_name="red and white target region"))


register_task(TaskAdapter("OpenDrawer-v1", "open the drawer by pulling its handle", "open", 200, "drawer", None,
                          articulation=True))
register_task(TaskAdapter("CloseDrawer-v1", "push the drawer closed", "close", 200, "drawer", None,
                          articulation=True))


def _fetch_oracle(state: dict):
    """Fetch subtasks: the object (or handle) until the subtask condition holds, then the rest TCP."""
    if state.get("subtask_condition"):
        return state["ee_rest"], (-1.0 if state["is_grasped"] else 1.0), "return-to-rest"
    if state["is_grasped"] and state.get("goal") is not None:
        return state["goal"], -1.0, "carry"
    return state["obj"], 1.0, "reach"


def _fetch_extra(env, b: int) -> dict:
    return {"ee_rest": _np(env.ee_rest_world_pos[b]).astype(np.float64),
            "subtask_condition": bool(_np(env.evaluate()["subtask_condition"])[b])}


for _id, _text, _sub, _target, _goal in (
        ("FetchPick-v1", "pick up the red cube from the counter", "pick", "cube", None),
        ("FetchPlace-v1", "place the red cube on the side table", "place", "cube", "goal_site"),
        ("FetchOpen-v1", "open the drawer of the cabinet on the counter", "open", "drawer", None),
        ("FetchClose-v1", "close the drawer of the cabinet on the counter", "close", "drawer", None)):
    register_task(TaskAdapter(_id, _text, _sub, 200, _target, _goal, camera="fetch_head", goal_radius=0.15,
                              oracle=_fetch_oracle, extra_state=_fetch_extra,
                              articulation=_sub in ("open", "close"),
                              env_kwargs={"robot_uids": "fetch"}))


def get_task(name: str) -> tuple[TaskAdapter, dict]:
    """Adapter and shift spec for ``"<env id>"`` or ``"<env id>@<shift>"``.

    Example:
        >>> task, shift = get_task("PickCube-v1@qpos0.2")
        >>> task.horizon, shift
        (150, {'robot_init_qpos_noise': 0.2})
    """
    from eve_gym.tasks.gym_tasks import get_gym_task, is_gym_task
    from eve_gym.tasks.shifts import parse_shift

    if is_gym_task(name):  # a plain Gymnasium task (Pendulum-v1, ...): eve_gym.tasks.gym_tasks
        return get_gym_task(name)  # type: ignore[return-value]
    env_id, _, shift_name = name.partition("@")
    if env_id not in TASKS:
        raise KeyError(f"unknown task {env_id!r}; known: {sorted(TASKS)}")
    return TASKS[env_id], parse_shift(shift_name)


def make_task_env(name: str, control_mode: str, **kwargs) -> tuple[TaskAdapter, Any]:
    """Builds ``"<env id>[@<shift>]"`` for a controller: the task's horizon and kwargs, the shift's
    kwargs and wrappers. ``kwargs`` go to :func:`eve_gym.envs.make_env` (``render_mode``,
    ``sensor_size``, ``max_episode_steps`` to replace the task's horizon, ...). Returns ``(task, env)``."""
    from eve_gym.envs import make_env
    from eve_gym.tasks.gym_tasks import is_gym_task, make_gym_task_env
    from eve_gym.tasks.shifts import apply_shift, env_kwargs, sized_env_id

    if is_gym_task(name):  # a plain Gymnasium env as a BatchedEnv; ManiSkill-only kwargs are ignored
        return make_gym_task_env(name, max_episode_steps=kwargs.get("max_episode_steps"))  # type: ignore[return-value]
    task, shift = get_task(name)
    env_id = sized_env_id(task.env_id, shift["object_scale"]) if "object_scale" in shift else task.env_id
    horizon = kwargs.pop("max_episode_steps", None) or task.horizon
    env = make_env(env_id, control_mode=control_mode, max_episode_steps=horizon,
                   **{**task.env_kwargs, **env_kwargs(shift), **kwargs})
    return task, apply_shift(env, shift, task)
