"""The verifier's input: what a verifier sees of one env at an intervention, built in one place.

:func:`make_context_fn` returns the ``context_fn(unwrapped_env, env_idx, info, step=None)`` that
:class:`~eve_gym.wrappers.VerifierEnsemble` calls when a trigger fires. It builds a
:class:`~eve_gym.verifiers.base.VerifierInput` from four sources, each read here and nowhere else:

- the candidates, read from the contract (``info["eve"]["candidates"]["chunks"]``, :mod:`eve_gym.keys`);
- the robot's poses (TCP, joints, root) from the simulator;
- the candidates decoded into world TCP paths (:mod:`eve_gym.robots.path_decoder`, with the calibrated
  gain of the policy's control mode) and a primitive mapper (displacement -> action chunk,
  :func:`primitive_mapper_factory`);
- the camera, rendered on demand and framed on the gripper, the paths and the objects the task names
  (:func:`render_view`, :func:`frame_view`); ``make_context_fn(..., images=False)`` (the stack's choice
  when no verifier reads pixels, :func:`~eve_gym.verifiers.base.needs_images`) sets the camera up the same
  way and reads its parameters but captures no image: the oracle's input without its renders.

The task adapter (:class:`~eve_gym.tasks.registry.TaskAdapter`) contributes only task knowledge: the
instruction, the camera's name, the goal, the named objects (``landmarks``) and the privileged
``state`` the oracle reads. A task without a camera (a plain Gymnasium task) gets the candidates and
the chunk bookkeeping only; a task that defines ``context_fn(policy)`` builds its own input.
"""
from __future__ import annotations

import os
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from eve_gym.keys import CANDIDATES, EVE
from eve_gym.ops.camera import project_points
from eve_gym.ops.ee_control import displacement_to_ee_actions
from eve_gym.ops.legibility import SEPARATION_GOAL_PX, choose_framing, crop_intrinsic
from eve_gym.ops.selection import select_diverse, select_legible
from eve_gym.robots.fetch_decoder import fetch_context_parts, is_fetch
from eve_gym.robots.panda import EE_DELTA_POS_GAIN, JOINT_DELTA_POS_GAIN, PandaKinematics
from eve_gym.robots.path_decoder import make_path_decoder
from eve_gym.verifiers.base import CONTEXT_SUFFIX, VerifierInput

if TYPE_CHECKING:
    from eve_gym.policies.base import ChunkPolicy
    from eve_gym.tasks.registry import TaskAdapter

__all__ = ["CONTEXT_SUFFIX", "PRIMITIVE_REACH_M", "ContextFn", "build_verifier_input", "candidates_input",
           "frame_view", "make_context_fn", "primitive_mapper_factory", "render_view"]

ContextFn = Callable[..., VerifierInput]
"""``context_fn(unwrapped_env, env_idx, info, step=None) -> VerifierInput``."""

PRIMITIVE_REACH_M = 0.06
"""Half size of the box around the gripper that the context view keeps in frame (nudges are 5 cm)."""
_BOX = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
"""Corners of a unit cube: an object of half size r is framed by its 8 corners pos + r * _BOX."""


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def _candidates(info: dict, b: int) -> np.ndarray:
    """(K, H, A) float32 candidate chunks of env ``b``, read through the contract's keys."""
    return _np(info[EVE][CANDIDATES]["chunks"][b]).astype(np.float32)


def _chunk_meta(meta, task, b: int, step: int | None) -> dict[str, Any]:
    return {"env_idx": b, "task": task.env_id, "step": step, "chunk_size": meta.chunk_size,
            "action_offset": meta.action_offset, "n_action_steps": meta.n_action_steps}


# ---------------------------------------------------------------------- primitive mapping
def primitive_mapper_factory(policy: ChunkPolicy, kinematics: PandaKinematics | None = None):
    """Returns ``factory(qpos, base_pose) -> mapper(displacement, gripper_cmd, H) -> (traj, mask)``.

    The displacement is spread over the rows that will be executed next,
    ``[action_offset, action_offset + n_action_steps)``; other rows are masked out.
    """
    meta = policy.metadata
    off, n, a = meta.action_offset, meta.n_action_steps, meta.action_dim
    gi = meta.gripper_index if meta.gripper_index is not None else -1

    def factory(qpos: np.ndarray, base_pose: np.ndarray):
        def mapper(disp, grip, h):
            traj = np.zeros((h, a), np.float32)
            mask = np.zeros((h, a), bool)
            if meta.control_mode in ("pd_ee_delta_pos", "pd_ee_delta_pose"):
                t, m = displacement_to_ee_actions(np.asarray(disp), n, gain=EE_DELTA_POS_GAIN,
                                                  base_quat_wxyz=base_pose[3:], action_dim=a,
                                                  gripper_index=gi, gripper_cmd=grip)
            elif meta.control_mode == "pd_joint_delta_pos":
                kin = kinematics or PandaKinematics()
                t, m = kin.displacement_to_joint_actions(qpos, np.asarray(disp), n, base_pose, gripper_cmd=grip)
            else:
                raise ValueError(f"no primitive mapper for control mode {meta.control_mode!r}")
            traj[off:off + n], mask[off:off + n] = np.asarray(t), np.asarray(m)
            return traj, mask
        return mapper
    return factory


# ---------------------------------------------------------------------- the context function
def make_context_fn(policy: ChunkPolicy, task, *, images: bool = True) -> ContextFn:
    """``context_fn(unwrapped_env, env_idx, info, step=None) -> VerifierInput`` for ``task`` and ``policy``.

    Builds the path decoder (calibrated gain; Panda FK for joint control) and the primitive mapper
    once. A task with ``camera=None`` gets :func:`candidates_input`; a task that defines
    ``context_fn(policy)`` supplies its own. ``images=False``: the inputs carry no images or depth
    (``build_verifier_input(render=False)``), for verifiers that read none (the oracle's); everything
    else, camera parameters and view metadata included, is the same.
    """
    if hasattr(task, "context_fn"):
        return task.context_fn(policy)
    if getattr(task, "camera", None) is None:
        def blind(unwrapped, b, info, step=None):
            return candidates_input(task, policy, b, info, step=step)
        return blind
    meta = policy.metadata
    if is_fetch(task):  # Fetch (MS-HAB): arm, torso and base rows decoded with Fetch's FK
        decoder, factory = fetch_context_parts(policy)
    else:
        kin = PandaKinematics() if meta.control_mode == "pd_joint_delta_pos" else None
        gain = JOINT_DELTA_POS_GAIN if kin is not None else EE_DELTA_POS_GAIN
        decoder = make_path_decoder(meta.control_mode, gain=gain, kinematics=kin)
        factory = primitive_mapper_factory(policy, kin)

    def context_fn(unwrapped, b, info, step=None):
        return build_verifier_input(task, unwrapped, b, info, policy=policy, decoder=decoder,
                                    mapper_factory=factory, step=step, render=images)

    return context_fn


def candidates_input(task, policy: ChunkPolicy, b: int, info: dict, *, step: int | None = None) -> VerifierInput:
    """The input of a task without a camera: the candidates and the chunk bookkeeping (no images)."""
    meta = policy.metadata
    return VerifierInput(
        instruction=task.instruction, images={}, camera_params={}, tcp_pose=np.zeros(7),
        control_mode=meta.control_mode, action_low=np.asarray(meta.action_low, np.float32),
        action_high=np.asarray(meta.action_high, np.float32), candidates=_candidates(info, b),
        meta=_chunk_meta(meta, task, b, step))


def build_verifier_input(task: TaskAdapter, env, b: int, info: dict, *, policy: ChunkPolicy, decoder, mapper_factory,
                         step: int | None = None, render: bool = True) -> VerifierInput:
    """Everything a verifier may use about env ``b`` now; renders the camera on demand.

    The camera is framed on the gripper, the candidate paths and the named objects
    (:func:`frame_view`, :func:`render_view`); ``EVE_VERIFIER_VIEW=sensor`` keeps the sensor camera
    as configured (the view before framing, for comparisons).

    Args:
        task: a :class:`~eve_gym.tasks.registry.TaskAdapter` (instruction, camera, goal, landmarks, state).
        env: the unwrapped ManiSkill3 env.
        b: the env index.
        info: the step's info, with ``info["eve"]["candidates"]``.
        policy: the ChunkPolicy (its metadata: control mode, action bounds, chunk rows).
        decoder: ``(chunks, tcp_pose, qpos, base_pose) -> paths`` (:mod:`eve_gym.robots.path_decoder`).
        mapper_factory: :func:`primitive_mapper_factory`'s result.
        step: the env step, recorded in ``meta``.
        render: False: no image is captured (``images`` and ``depth`` are empty); the camera is set up
            as for the render and its parameters read back (:func:`render_view`'s ``capture=False``),
            so ``camera_params`` and ``meta["view"]`` are those of the rendered input.
    """
    meta = policy.metadata
    tcp_pose = _np(env.agent.tcp.pose.raw_pose[b]).astype(np.float64)
    qpos = _np(env.agent.robot.get_qpos()[b]).astype(np.float64)
    base_pose = _np(env.agent.robot.pose.raw_pose[b]).astype(np.float64)
    chunks = _candidates(info, b)
    future = chunks[:, meta.action_offset:]
    paths = np.asarray(decoder(future, tcp_pose, qpos, base_pose), dtype=np.float32)
    marks = task.landmarks(env, b)
    framed = os.environ.get("EVE_VERIFIER_VIEW", "framed") != "sensor"
    focus, level = (frame_view(env, task.camera, b, tcp_pose[:3], chunks, paths, marks) if framed
                    else (None, "sensor"))
    view = render_view(env, task.camera, b, focus, capture=render)
    images, cams, depth = {}, {}, {}
    if render:
        images[task.camera], depth[task.camera] = view["rgb"], view["depth"]
    if framed:  # the Primitive view: the gripper's reach (5 cm nudges) and the named objects
        reach = [tcp_pose[None, :3] + PRIMITIVE_REACH_M * _BOX]
        reach += [m["pos"][None] + m["radius"] * _BOX for m in marks.values()]
        context = render_view(env, task.camera, b, np.concatenate(reach), capture=render)
        key = task.camera + CONTEXT_SUFFIX
        if render:
            images[key], depth[key] = context["rgb"], context["depth"]
        cams[key] = {"intrinsic_cv": context["intrinsic_cv"], "extrinsic_cv": context["extrinsic_cv"]}
    cam = {task.camera: {"intrinsic_cv": view["intrinsic_cv"], "extrinsic_cv": view["extrinsic_cv"]}, **cams}
    return VerifierInput(
        instruction=task.instruction, images=images, camera_params=cam, tcp_pose=tcp_pose,
        control_mode=meta.control_mode, action_low=np.asarray(meta.action_low, np.float32),
        action_high=np.asarray(meta.action_high, np.float32), candidates=chunks, paths=paths,
        gripper_index=getattr(decoder, "gripper_index", meta.gripper_index), goal_pos=task.goal_pos(env, b),
        primitive_mapper=mapper_factory(qpos, base_pose), state=task.state(env, b),
        depth=depth, landmarks=marks,
        meta={**_chunk_meta(meta, task, b, step),
              "view": {"framed": framed, "framing": level, "zoom": view["zoom"],
                       "sensor_intrinsic_cv": view["sensor_intrinsic_cv"].round(4).tolist()}})


# ---------------------------------------------------------------------- the verifier view
def frame_view(env, camera: str, b: int, tcp: np.ndarray, chunks: np.ndarray, paths: np.ndarray,
               marks: dict[str, dict[str, Any]], *, num_paths: int = 5) -> tuple[np.ndarray | None, str]:
    """World points to frame the verifier view on, and the framing's name.

    Widest first: the gripper, every candidate's path, the named object and goal ("scene");
    without the goal ("object"); the gripper and the ``num_paths`` most diverse paths alone
    ("paths"). The first under which the paths Pivot would draw there
    (:func:`~eve_gym.ops.selection.select_legible`) keep their end markers >= 20 px apart
    (on 512 px) wins (:func:`eve_gym.ops.legibility.choose_framing`).
    """
    sensor = env._sensors.get(camera)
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


def render_view(env, camera: str, b: int = 0, focus: np.ndarray | None = None, *, margin: float = 0.12,
                max_zoom: float = 20.0, segmentation: bool = False, capture: bool = True) -> dict[str, Any]:
    """Renders sensor ``camera`` of sub-scene ``b``, zoomed onto the world points ``focus`` (N, 3).

    The camera keeps its pose; its focal length and principal point are set by
    :func:`eve_gym.ops.legibility.crop_intrinsic` (the points' bounding box fills the frame less
    ``margin`` per side, at most ``max_zoom`` times the sensor's focal length, never wider than
    it), and restored afterwards, so observations and later renders are unchanged. Objects the
    task hides from sensors (``_hidden_objects``) stay hidden. ``focus=None`` renders the sensor
    as configured. ``capture=False`` does all of it but the capture: the camera parameters as they
    would be rendered, no ``rgb`` / ``depth`` / ``segmentation`` (a capture is ~0.2 s of CPU rendering).

    Returns:
        ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32 camera depth in metres (inf where
        nothing was rendered); ``intrinsic_cv`` (3, 3) and ``extrinsic_cv`` (3, 4) float64 of the
        camera as rendered (read back from the camera); ``zoom`` (focal over the sensor's);
        ``sensor_intrinsic_cv`` (3, 3) the sensor's own K (the view before framing);
        ``segmentation`` (H, W) int per-actor ids when asked.
    """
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
        if capture:
            sensor.capture()
            obs = sensor.get_obs(rgb=True, depth=True, position=False, segmentation=segmentation)
        params = sensor.get_params()
        out = {"intrinsic_cv": _np(params["intrinsic_cv"][b]).astype(np.float64),
               "extrinsic_cv": _np(params["extrinsic_cv"][b]).astype(np.float64), "zoom": round(float(zoom), 4),
               "sensor_intrinsic_cv": k0}
        if not capture:
            return out
        out["rgb"] = _np(obs["rgb"][b]).astype(np.uint8)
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
