"""The task registry: every task's adapter, found by name without importing the simulator.

Gymnasium's way (``register(id=..., entry_point="module:attr")``, resolved when an env is made):
importing this module imports numpy and nothing heavier (no torch, mani_skill or sapien), so
``eve-eval --help``, preflight and the reports read task names, horizons, cameras and shifts for
free. What needs the simulator is named by an entry-point string and imported by :func:`load` when it
is used: the Fetch oracle and its privileged state (:mod:`eve_gym.tasks.fetch_oracle`), the event
signals (:mod:`eve_gym.tasks.signals`), the plain Gymnasium tasks (:mod:`eve_gym.tasks.gym_tasks`).
Building an env is :func:`eve_gym.tasks.adapters.make_task_env` (which registers the envs:
:mod:`~eve_gym.tasks.drawer`, :mod:`~eve_gym.tasks.fetch_home`, :mod:`~eve_gym.tasks.simpler_scene`).

A :class:`TaskAdapter` names the language instruction, the MS-HAB subtask used to label episodes,
the target object and goal (for the oracle and for goal marking), the camera the verifiers see, and
the horizon, which is always set explicitly (the registered 50 steps are shorter than the demos).
It reads the privileged state and the named objects of one env, which the verifier input
(:mod:`eve_gym.verifiers.inputs`: rendering, poses, candidates, decoding) puts before the verifiers,
and the phase-aware targets that :class:`~eve_gym.verifiers.oracle.OracleVerifier` scores against.
Tasks are addressed as ``"<env id>"`` or ``"<env id>@<shift>"`` (the shift kinds:
:mod:`eve_gym.tasks.shifts`), e.g. ``"PickCube-v1@qpos0.2"``.

Example:
    >>> task, shift = get_task("FetchPick-v1@basexy0.2")
    >>> task.camera, task.horizon, shift
    ('fetch_head', 200, {'base_xy_noise': 0.2})
"""

from __future__ import annotations

import dataclasses
import importlib
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from eve_gym.tasks.simpler_ids import CLEARANCE, INSTRUCTIONS, VERIFIER_CAMERA, pixel_id

__all__ = [
    "GYM_TASK_IDS",
    "MSHAB_IDS",
    "SIMPLER_ENV_IDS",
    "TASKS",
    "EntryPoint",
    "TaskAdapter",
    "env_kwargs",
    "get_task",
    "is_gym_task",
    "load",
    "parse_shift",
    "register_task",
    "sized_id",
]


def load(entry_point: str) -> Any:
    """``"module:attr"`` -> that attribute, importing the module (Gymnasium's entry points).

    The one place the registry reaches the simulator side; every entry point names a module of
    :mod:`eve_gym.tasks` (tests/tasks/test_registry.py resolves each).

    Example:
        >>> load("eve_gym.tasks.simpler_ids:pixel_id")("PutCubeOnPlate-v1")
        'PutCubeOnPlatePixels-v1'
    """
    module, _, attr = entry_point.partition(":")
    if not module or not attr:
        raise ValueError(f"entry point {entry_point!r}: expected 'module:attr'")
    return getattr(importlib.import_module(module), attr)


@dataclass(frozen=True)
class EntryPoint:
    """A function named by ``"module:attr"``, imported on its first call (an oracle or state reader that
    needs the simulator, held by an adapter without importing it)."""

    entry_point: str

    def __call__(self, *args, **kwargs):
        return load(self.entry_point)(*args, **kwargs)


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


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
        s = {
            "tcp": _np(env.agent.tcp.pose.p[b]).astype(np.float64),
            "obj": _pos(tgt, b),
            "gripper_open": bool(qpos[-1] > 0.03),
            "obj_quat": _np(tgt.pose.q[b]),
            "goal": self.goal_pos(env, b),
            "is_grasped": bool(_np(env.agent.is_grasping(tgt))[b]),
            "half_size": _half_size(env),
            "task": self.env_id,
        }
        if self.extra_state is not None:
            s.update(self.extra_state(env, b))
        return s

    def progress(self, env):
        """(B,) task progress, higher is better: minus the object's distance to its goal (or TCP-object).

        A torch tensor on the env's device (the env's poses are tensors: ``Tensor.norm`` is
        ``torch.linalg.norm``, so this module needs no torch import).
        """
        tgt = getattr(env, self.target)
        if self.goal is not None:
            return -(tgt.pose.p - getattr(env, self.goal).pose.p).norm(dim=-1)
        return -(env.agent.tcp.pose.p - tgt.pose.p).norm(dim=-1)

    def key_event(self, env):
        """(B,) bool tensor: the task's key event holds now (the target is grasped), for the "event" trigger.

        A push task never grasps, so the event never holds there and the trigger asks at every replan.
        """
        return env.agent.is_grasping(getattr(env, self.target)).bool().reshape(-1)

    def signals(self):
        """MS-HAB per-step signals for :class:`~eve_gym.wrappers.EpisodeOutcome`
        (:class:`eve_gym.tasks.signals.EventSignals`, imported here: it needs torch)."""
        return load("eve_gym.tasks.signals:EventSignals")(
            target=self.target, goal=self.goal, goal_radius=self.goal_radius, articulation=self.articulation
        )

    # -------------------------------------------------------------- what the verifiers are told
    def landmarks(self, env, b: int) -> dict[str, dict[str, Any]]:
        """The objects and goal the instruction names: name -> {"pos": (3,) world, "radius": m,
        "kind": "object" | "goal", "drawn": whether the verifier image must draw it}."""
        out: dict[str, dict[str, Any]] = {}
        if self.object_name is not None:
            out[self.object_name] = {
                "pos": _pos(getattr(env, self.target), b),
                "radius": _half_size(env),
                "kind": "object",
                "drawn": False,
            }
        if self.goal_name is not None and self.goal is not None:
            out[self.goal_name] = {
                "pos": self.goal_pos(env, b),
                "radius": 0.0,
                "kind": "goal",
                "drawn": self.goal_hidden,
            }
        return out

    def with_kwargs(self, **env_kwargs) -> TaskAdapter:
        return dataclasses.replace(self, env_kwargs={**self.env_kwargs, **env_kwargs})


# ---------------------------------------------------------------------- shift names
_TOKEN = re.compile(
    r"^(qpos|anoise|delay|tabletex|table|size|mass|fric|goal|cam|light|bg|distract|pcam|basexy|baseyaw"
    r"|ddamp)(-?[0-9.]+)$"
)
_KEYS = {
    "qpos": "robot_init_qpos_noise",
    "anoise": "action_noise",
    "delay": "action_delay",
    "table": "table_height",
    "size": "object_scale",
    "mass": "mass_scale",
    "fric": "friction",
    "goal": "goal_offset",
    "cam": "camera_jitter",
    "basexy": "base_xy_noise",
    "baseyaw": "base_yaw_noise",
    "ddamp": "drawer_damping_scale",
    **{k: "visual_" + k for k in ("light", "tabletex", "bg", "distract", "pcam")},  # simpler_variants
}
_SCENE_KEYS = ("table_height", "mass_scale", "friction", "goal_offset", "camera_jitter")
# passed to gym.make as they are
_ENV_KEYS = ("robot_init_qpos_noise", "base_xy_noise", "base_yaw_noise", "drawer_damping_scale")
_SIZED = ("PickCube-v1", "PushCube-v1", "PullCube-v1")


def parse_shift(spec: str) -> dict:
    """``"qpos0.2+delay1"`` -> ``{"robot_init_qpos_noise": 0.2, "action_delay": 1}`` (the kinds:
    :mod:`eve_gym.tasks.shifts`).

    Example:
        >>> parse_shift("qpos0.1+anoise0.25")
        {'robot_init_qpos_noise': 0.1, 'action_noise': 0.25}
        >>> parse_shift("table-0.03+mass5")
        {'table_height': -0.03, 'mass_scale': 5.0}
    """
    out: dict = {}
    for tok in filter(None, spec.split("+")):
        m = _TOKEN.match(tok)
        if not m:
            raise ValueError(f"unknown shift {tok!r}; expected one of " + ", ".join(f"{k}<value>" for k in _KEYS))
        kind, val = m.groups()
        try:
            value = float(val)
        except ValueError:
            raise ValueError(f"shift {tok!r}: {val!r} is not a number") from None
        key = _KEYS[kind]
        if key == "action_delay":
            value = int(value)
        if key != "table_height" and value < 0:
            raise ValueError(f"shift {tok!r} must be >= 0")
        if key in ("object_scale", "mass_scale") and value <= 0:
            raise ValueError(f"shift {tok!r}: a scale must be > 0")
        out[key] = value
    return out


def env_kwargs(shift: dict) -> dict:
    """The ``gym.make`` keyword parts of ``shift``."""
    out = {k: v for k, v in shift.items() if k in _ENV_KEYS}
    visual = {k[len("visual_") :]: v for k, v in shift.items() if k.startswith("visual_")}
    if visual:  # only the SimplerEnv-style tasks (eve_gym.tasks.simpler_scene) take this kwarg
        out["visual_variants"] = visual
    return out


def sized_id(env_id: str, scale: float) -> str:
    """The id of ``env_id`` with its object scaled by ``scale`` (registered when the env is built:
    :func:`eve_gym.tasks.shifts.sized_env_id`); raises ValueError where ``size<s>`` does not apply.

    Example:
        >>> sized_id("PickCube-v1", 1.5)
        'PickCube-size1.5-v1'
    """
    if env_id not in _SIZED:
        raise ValueError(
            f"size<s> is supported on PickCube-v1, PushCube-v1 and PullCube-v1, not {env_id!r} "
            "(its object sizes are literals in the scene builder)"
        )
    name, _, version = env_id.rpartition("-v")
    return f"{name}-size{scale:g}-v{version}"


# ---------------------------------------------------------------------- oracle targets
def _pick_then(
    state: dict, place: np.ndarray, release: bool, clearance: float = 0.0
) -> tuple[np.ndarray, float | None, str]:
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


def _simpler_oracle(clearance: float):
    def oracle(state: dict):
        return _pick_then(state, state["place"], release=True, clearance=clearance)

    return oracle


def _simpler_extra(env, b: int) -> dict:
    return {"place": _np(env._place_point()[b]).astype(np.float64)}


# ---------------------------------------------------------------------- the registry
TASKS: dict[str, TaskAdapter] = {}


def register_task(task: TaskAdapter) -> TaskAdapter:
    TASKS[task.env_id] = task
    return task


# ManiSkill3's Panda tabletop tasks
register_task(
    TaskAdapter(
        "PickCube-v1",
        "pick up the red cube and move it to the green goal point",
        "pick",
        150,
        "cube",
        "goal_site",
        oracle=_pick_cube_oracle,
        object_name="red cube",
        goal_name="green goal point",
        goal_hidden=True,
    )
)
register_task(
    TaskAdapter(
        "StackCube-v1",
        "pick up the red cube and stack it on top of the green cube",
        "place",
        250,
        "cubeA",
        "cubeB",
        oracle=_stack_cube_oracle,
        extra_state=_stack_extra,
        object_name="red cube",
        goal_name="green cube",
    )
)
register_task(
    TaskAdapter(
        "PlaceSphere-v1",
        "pick up the blue ball and place it in the small bin",
        "place",
        150,
        "obj",
        "bin",
        goal_radius=0.03,
        oracle=_place_sphere_oracle,
        extra_state=_place_sphere_extra,
        object_name="blue ball",
        goal_name="small bin",
    )
)
register_task(
    TaskAdapter(
        "PushCube-v1",
        "push the blue cube into the red and white target region",
        "place",
        100,
        "obj",
        "goal_region",
        goal_radius=0.1,
        oracle=_push_oracle(1.0),
        object_name="blue cube",
        goal_name="red and white target region",
    )
)
register_task(
    TaskAdapter(
        "PullCube-v1",
        "pull the blue cube back into the red and white target region",
        "place",
        100,
        "obj",
        "goal_region",
        goal_radius=0.1,
        oracle=_push_oracle(-1.0),
        object_name="blue cube",
        goal_name="red and white target region",
    )
)

# the offline articulated tasks (envs: eve_gym.tasks.drawer)
register_task(
    TaskAdapter(
        "OpenDrawer-v1", "open the drawer by pulling its handle", "open", 200, "drawer", None, articulation=True
    )
)
register_task(TaskAdapter("CloseDrawer-v1", "push the drawer closed", "close", 200, "drawer", None, articulation=True))

# the Fetch home subtasks (envs: eve_gym.tasks.fetch_home; oracle: the expert's phases, eve_gym.tasks.fetch_oracle)
for _id, _text, _sub, _target, _goal in (
    ("FetchPick-v1", "pick up the red cube from the counter", "pick", "cube", None),
    ("FetchPlace-v1", "place the red cube on the side table", "place", "cube", "goal_site"),
    ("FetchOpen-v1", "open the drawer of the cabinet on the counter", "open", "drawer", None),
    ("FetchClose-v1", "close the drawer of the cabinet on the counter", "close", "drawer", None),
):
    register_task(
        TaskAdapter(
            _id,
            _text,
            _sub,
            200,
            _target,
            _goal,
            camera="fetch_head",
            goal_radius=0.15,
            oracle=EntryPoint("eve_gym.tasks.fetch_oracle:fetch_oracle"),
            extra_state=EntryPoint("eve_gym.tasks.fetch_oracle:fetch_extra_state"),
            articulation=_sub in ("open", "close"),
            object_name="red cube" if _target == "cube" else None,
            env_kwargs={"robot_uids": "fetch"},
        )
    )

# the SimplerEnv-style put-on tasks and their pixel-observed twins (envs: eve_gym.tasks.simpler_scene)
for _id, _obj, _goal, _radius in (
    ("PutCubeOnPlate-v1", "red cube", "plate", 0.08),
    ("PutSphereInBasket-v1", "blue ball", "yellow basket", 0.06),
    ("StackGreenOnYellow-v1", "green block", "yellow block", 0.04),
):
    for _task_id in (_id, pixel_id(_id)):
        register_task(
            TaskAdapter(
                _task_id,
                INSTRUCTIONS[_id],
                "place",
                160,
                "source",
                "target",
                camera=VERIFIER_CAMERA,
                goal_radius=_radius,
                oracle=_simpler_oracle(CLEARANCE[_id]),
                extra_state=_simpler_extra,
                object_name=_obj,
                goal_name=_goal,
            )
        )

# external envs that need downloads (built by eve_gym.tasks.external.make_external_env)
MSHAB_IDS = ("PickSubtaskTrain-v0", "PlaceSubtaskTrain-v0", "OpenSubtaskTrain-v0")
SIMPLER_ENV_IDS = ("PutCarrotOnPlateInScene-v1", "PutEggplantInBasketScene-v1", "PutSpoonOnTableClothInScene-v1")
for _t in (
    TaskAdapter(
        "PickSubtaskTrain-v0", "pick up the target object", "pick", 200, "subtask_objs", None, camera="fetch_hand"
    ),
    TaskAdapter(
        "PlaceSubtaskTrain-v0",
        "place the held object at the goal",
        "place",
        200,
        "subtask_objs",
        None,
        camera="fetch_hand",
    ),
    TaskAdapter(
        "OpenSubtaskTrain-v0",
        "open the fridge or drawer",
        "open",
        200,
        "subtask_articulations",
        None,
        camera="fetch_hand",
        articulation=True,
    ),
    TaskAdapter(
        "PutCarrotOnPlateInScene-v1", "put the carrot on the plate", "place", 60, "objs", None, camera="3rd_view_camera"
    ),
    TaskAdapter(
        "PutEggplantInBasketScene-v1",
        "put the eggplant in the basket",
        "place",
        120,
        "objs",
        None,
        camera="3rd_view_camera",
    ),
    TaskAdapter(
        "PutSpoonOnTableClothInScene-v1",
        "put the spoon on the towel",
        "place",
        60,
        "objs",
        None,
        camera="3rd_view_camera",
    ),
):
    register_task(_t)

GYM_TASK_IDS = ("Pendulum-v1",)
"""Plain Gymnasium tasks (:data:`eve_gym.tasks.gym_tasks.GYM_TASKS`, resolved by :func:`get_task`)."""


def is_gym_task(name: str) -> bool:
    """Whether ``"<env id>[@<shift>]"`` names a plain Gymnasium task (Pendulum-v1, ...)."""
    return name.partition("@")[0] in GYM_TASK_IDS


def get_task(name: str) -> tuple[TaskAdapter, dict]:
    """Adapter and shift spec for ``"<env id>"`` or ``"<env id>@<shift>"``.

    A plain Gymnasium task returns its :class:`~eve_gym.tasks.gym_tasks.GymTask` (importing that module).

    Example:
        >>> task, shift = get_task("PickCube-v1@qpos0.2")
        >>> task.horizon, shift
        (150, {'robot_init_qpos_noise': 0.2})
    """
    if is_gym_task(name):  # a plain Gymnasium task (Pendulum-v1, ...): eve_gym.tasks.gym_tasks
        return load("eve_gym.tasks.gym_tasks:get_gym_task")(name)
    env_id, _, shift_name = name.partition("@")
    if env_id not in TASKS:
        raise KeyError(f"unknown task {env_id!r}; known: {sorted(TASKS)}")
    return TASKS[env_id], parse_shift(shift_name)
