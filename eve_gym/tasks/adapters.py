"""Task adapters: what eve_gym must know about a task beyond its Gymnasium interface.

A :class:`TaskAdapter` names the language instruction, the MS-HAB subtask used to label episodes,
the target object and goal (for the oracle and for goal marking), the camera the verifiers see, and
the horizon, which is always set explicitly (the registered 50 steps are shorter than the demos).
It reads the privileged state and the named objects of one env, which the verifier input
(:mod:`eve_gym.verifiers.inputs`: rendering, poses, candidates, decoding) puts before the verifiers,
and the phase-aware targets that :class:`OracleVerifier` scores against. Tasks are addressed as
``"<env id>"`` or ``"<env id>@<shift>"`` (see :mod:`eve_gym.tasks.shifts`), e.g. ``"PickCube-v1@qpos0.2"``.
"""
from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from eve_gym.sim import build_env
from eve_gym.tasks.fetch_oracle import fetch_extra_state, fetch_oracle
from eve_gym.tasks.gym_tasks import get_gym_task, is_gym_task, make_gym_task_env
from eve_gym.tasks.shifts import apply_shift, env_kwargs, parse_shift, sized_env_id
from eve_gym.tasks.signals import EventSignals

__all__ = ["TaskAdapter", "TASKS", "get_task", "make_task_env", "register_task"]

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

    def key_event(self, env) -> torch.Tensor:
        """(B,) bool: the task's key event holds now (the target is grasped), for the "event" trigger.

        A push task never grasps, so the event never holds there and the trigger asks at every replan.
        """
        return torch.as_tensor(env.agent.is_grasping(getattr(env, self.target))).bool().reshape(-1)

    def signals(self):
        """MS-HAB per-step signals for :class:`~eve_gym.wrappers.EpisodeOutcome`."""
        return EventSignals(target=self.target, goal=self.goal, goal_radius=self.goal_radius,
                            articulation=self.articulation)

    # -------------------------------------------------------------- what the verifiers are told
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

    def with_kwargs(self, **env_kwargs) -> TaskAdapter:
        return dataclasses.replace(self, env_kwargs={**self.env_kwargs, **env_kwargs})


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
register_task(TaskAdapter("PushCube-v1", "push the blue cube into the red and white target region", "place", 100,
                          "obj", "goal_region", goal_radius=0.1, oracle=_push_oracle(1.0),
                          object_name="blue cube", goal_name="red and white target region"))
register_task(TaskAdapter("PullCube-v1", "pull the blue cube back into the red and white target region", "place", 100,
                          "obj", "goal_region", goal_radius=0.1, oracle=_push_oracle(-1.0),
                          object_name="blue cube", goal_name="red and white target region"))


register_task(TaskAdapter("OpenDrawer-v1", "open the drawer by pulling its handle", "open", 200, "drawer", None,
                          articulation=True))
register_task(TaskAdapter("CloseDrawer-v1", "push the drawer closed", "close", 200, "drawer", None,
                          articulation=True))


def _fetch_oracle(state: dict):
    """Fetch subtasks: the expert's phases (approach, grasp, lift / pull, ...; eve_gym.tasks.fetch_oracle)."""
    return fetch_oracle(state)


def _fetch_extra(env, b: int) -> dict:
    return fetch_extra_state(env, b)


for _id, _text, _sub, _target, _goal in (
        ("FetchPick-v1", "pick up the red cube from the counter", "pick", "cube", None),
        ("FetchPlace-v1", "place the red cube on the side table", "place", "cube", "goal_site"),
        ("FetchOpen-v1", "open the drawer of the cabinet on the counter", "open", "drawer", None),
        ("FetchClose-v1", "close the drawer of the cabinet on the counter", "close", "drawer", None)):
    register_task(TaskAdapter(_id, _text, _sub, 200, _target, _goal, camera="fetch_head", goal_radius=0.15,
                              oracle=_fetch_oracle, extra_state=_fetch_extra,
                              articulation=_sub in ("open", "close"),
                              object_name="red cube" if _target == "cube" else None,
                              env_kwargs={"robot_uids": "fetch"}))


def get_task(name: str) -> tuple[TaskAdapter, dict]:
    """Adapter and shift spec for ``"<env id>"`` or ``"<env id>@<shift>"``.

    Example:
        >>> task, shift = get_task("PickCube-v1@qpos0.2")
        >>> task.horizon, shift
        (150, {'robot_init_qpos_noise': 0.2})
    """
    if is_gym_task(name):  # a plain Gymnasium task (Pendulum-v1, ...): eve_gym.tasks.gym_tasks
        return get_gym_task(name)  # type: ignore[return-value]
    env_id, _, shift_name = name.partition("@")
    if env_id not in TASKS:
        raise KeyError(f"unknown task {env_id!r}; known: {sorted(TASKS)}")
    return TASKS[env_id], parse_shift(shift_name)


def make_task_env(name: str, control_mode: str, **kwargs) -> tuple[TaskAdapter, Any]:
    """Builds ``"<env id>[@<shift>]"`` for a controller: the task's horizon and kwargs, the shift's
    kwargs and wrappers. ``kwargs`` go to :func:`eve_gym.sim.build_env` (``render_mode``,
    ``sensor_size``, ``max_episode_steps`` to replace the task's horizon, ...). Returns ``(task, env)``."""
    if is_gym_task(name):  # a plain Gymnasium env as a BatchedEnv; ManiSkill-only kwargs are ignored
        return make_gym_task_env(name, max_episode_steps=kwargs.get("max_episode_steps"))  # type: ignore[return-value]
    task, shift = get_task(name)
    shift_name = name.partition("@")[2]
    env_id = sized_env_id(task.env_id, shift["object_scale"]) if "object_scale" in shift else task.env_id
    horizon = kwargs.pop("max_episode_steps", None) or task.horizon
    shift_kwargs = env_kwargs(shift)
    try:
        env = build_env(env_id, control_mode=control_mode, max_episode_steps=horizon,
                        **{**task.env_kwargs, **shift_kwargs, **kwargs})
    except TypeError as e:  # a shift token whose env kwarg this env does not take (basexy on a Panda task, ...)
        refused = [k for k in shift_kwargs if f"unexpected keyword argument '{k}'" in str(e)]
        if not refused:  # some other TypeError: not the shift's doing
            raise
        raise ValueError(f"shift {shift_name!r} does not apply to {env_id} (its env kwargs "
                         f"{refused} are not accepted: {e})") from None
    return task, apply_shift(env, shift, task)
