"""The oracle's phase targets on the Fetch subtasks (what ``TaskAdapter.oracle`` returns for them).

:func:`fetch_oracle` maps the privileged state of one env (``TaskAdapter.state`` plus
:func:`fetch_extra_state`) to ``(TCP waypoint (3,) world, gripper +1 open / -1 closed, phase)``,
the waypoint the oracle Pivot scores decoded TCP paths against and the oracle Primitive reduces
the TCP's distance to. The phases follow the scripted expert (``eve_gym.tasks.fetch_expert``):

* Pick: ``approach`` (the cube is out of the arm's reach from the base: a path that drives the base
  closer wins), ``pre-grasp`` (above the cube), ``descend``, ``grasp`` (close on it), ``lift``
  (0.15 m up), ``return-to-rest`` (the TCP's rest position with the base where it is, MS-HAB's
  ``ee_rest``).
* Place: ``carry`` (above the goal), ``lower``, ``release``, ``retreat`` (up, away from the cube),
  ``return-to-rest``; a dropped cube is picked again (the Pick phases).
* Open / Close: ``approach``, ``reach-handle`` (above the handle), ``descend``, ``grasp``,
  ``pull`` / ``push`` (the handle to where the drawer is open / shut), ``release``, ``retreat``
  (back and up, clear of the drawer), ``return-to-rest``.

Example:
    >>> import numpy as np
    >>> st = {"subtask": "pick", "tcp": np.array([0.3, 0.0, 1.0]), "obj": np.array([1.0, 0.0, 0.775]),
    ...       "base_xy": np.zeros(2), "base_yaw": 0.0, "is_grasped": False, "subtask_condition": False,
    ...       "ee_rest": np.array([0.5, 0.0, 1.25]), "counter_top": 0.75, "cube_half": 0.025}
    >>> fetch_oracle(st)[1:], fetch_oracle({**st, "base_xy": np.array([0.3, 0.0])})[1:]
    ((1.0, 'approach'), (1.0, 'pre-grasp'))
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from eve_gym.tasks.fetch_home import COUNTER_TOP, CUBE_HALF

__all__ = ["FETCH_PHASES", "REACH_M", "fetch_extra_state", "fetch_oracle"]

REACH_M = 0.8
"""Horizontal base-to-target distance beyond which the arm cannot reach (the rest TCP is 0.51 m
ahead of the base; the expert works at 0.6 m for the cube, 0.72 m for the handle)."""
FACING_RAD = 0.6
"""The target further than this off the base's heading is out of reach too (the expert turns first)."""
ABOVE_M = 0.12  # pre-grasp height above the cube (the expert's)
HANDLE_ABOVE_M = 0.1  # above the handle before descending onto it (the expert's)
LIFT_M = 0.15
XY_TOL, Z_TOL, GRASP_TOL = 0.015, 0.015, 0.02  # the expert closes ~1 cm above the handle point
FETCH_PHASES = {
    "pick": ("approach", "pre-grasp", "descend", "grasp", "lift", "return-to-rest"),
    "place": ("carry", "lower", "release", "retreat", "return-to-rest"),
    "open": ("approach", "reach-handle", "descend", "grasp", "pull", "release", "retreat", "return-to-rest"),
    "close": ("approach", "reach-handle", "descend", "grasp", "push", "release", "retreat", "return-to-rest"),
}
"""The phase names each subtask's oracle can return (what the intervention log records)."""


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def fetch_extra_state(env: Any, b: int) -> dict[str, Any]:
    """The Fetch subtasks' privileged state beyond ``TaskAdapter.state`` (env ``b``)."""

    qpos = _np(env.agent.robot.get_qpos()[b]).astype(np.float64)
    base = env.base_pose
    info = env.evaluate()
    qmin, qmax = (float(_np(v[b])) for v in env._qlimits())
    return {"subtask": env.subtask, "ee_rest": _np(env.ee_rest_world_pos[b]).astype(np.float64),
            "subtask_condition": bool(_np(info["subtask_condition"])[b]),
            "base_xy": _np(base.p[b, :2]).astype(np.float64), "base_yaw": float(qpos[2]),
            "cube": _np(env.cube.pose.p[b]).astype(np.float64), "cube_half": CUBE_HALF,
            "counter_top": COUNTER_TOP, "handle": _np(env.handle_pose.p[b]).astype(np.float64),
            "open_dir": _np(env.open_direction[b]).astype(np.float64),
            "drawer_q": float(_np(env.drawer_qpos[b])), "drawer_qmin": qmin, "drawer_qmax": qmax,
            "grasped_cube": bool(_np(env.agent.is_grasping(env.cube))[b])}


def _out_of_reach(state: dict, target: np.ndarray) -> bool:
    d = target[:2] - np.asarray(state["base_xy"])
    off = (np.arctan2(d[1], d[0]) - state["base_yaw"] + np.pi) % (2 * np.pi) - np.pi
    return bool(np.linalg.norm(d) > REACH_M or abs(off) > FACING_RAD)


def _grasp(state: dict, obj: np.ndarray, above: float, far_phase: str, above_phase: str):
    """Approach / above / descend / grasp onto ``obj`` with an open gripper."""
    tcp = state["tcp"]
    pre = obj + np.array([0.0, 0.0, above])
    if _out_of_reach(state, obj):
        return pre, 1.0, far_phase
    if np.linalg.norm(tcp[:2] - obj[:2]) > XY_TOL:
        return pre, 1.0, above_phase
    if tcp[2] > obj[2] + Z_TOL or np.linalg.norm(tcp - obj) > GRASP_TOL:
        return obj.copy(), 1.0, "descend"
    return obj.copy(), -1.0, "grasp"


def _pick(state: dict):
    cube = np.asarray(state["obj"] if state["subtask"] == "pick" else state["cube"], np.float64)
    grasped = state["is_grasped"] if state["subtask"] == "pick" else state["grasped_cube"]
    if not grasped:
        return _grasp(state, cube, ABOVE_M, "approach", "pre-grasp")
    if cube[2] < state["counter_top"] + state["cube_half"] + LIFT_M - 0.02:
        return np.array([*state["tcp"][:2], state["counter_top"] + state["cube_half"] + LIFT_M]), -1.0, "lift"
    return np.asarray(state["ee_rest"]), -1.0, "return-to-rest"


def _place(state: dict):
    tcp, cube, goal = state["tcp"], np.asarray(state["cube"]), np.asarray(state["goal"])
    if state["subtask_condition"]:  # let go at the goal
        if np.linalg.norm(tcp - cube) < 0.1:
            return cube + np.array([0.0, 0.0, LIFT_M]), 1.0, "retreat"
        return np.asarray(state["ee_rest"]), 1.0, "return-to-rest"
    if not state["grasped_cube"]:
        if np.linalg.norm(cube - goal) <= 0.15 and tcp[2] > cube[2] + 0.05:  # released there, backing off
            return cube + np.array([0.0, 0.0, LIFT_M]), 1.0, "retreat"
        return _pick({**state, "subtask": "place"})  # dropped: pick it again
    if np.linalg.norm(cube[:2] - goal[:2]) > 0.03:
        return goal + np.array([0.0, 0.0, 0.1]), -1.0, "carry"
    if cube[2] > goal[2] + 0.02:
        return goal + np.array([0.0, 0.0, 0.01]), -1.0, "lower"
    return tcp.copy(), 1.0, "release"


def _drawer(state: dict, opening: bool):
    tcp, handle, d = state["tcp"], np.asarray(state["handle"]), np.asarray(state["open_dir"])
    if state["subtask_condition"]:
        if state["is_grasped"]:
            return tcp.copy(), 1.0, "release"
        if np.linalg.norm(tcp - handle) < 0.12:
            return handle + 0.05 * d + np.array([0.0, 0.0, 0.2]), 1.0, "retreat"
        return np.asarray(state["ee_rest"]), 1.0, "return-to-rest"
    if not state["is_grasped"]:
        return _grasp(state, handle, HANDLE_ABOVE_M, "approach", "reach-handle")
    q, qmin, qmax = state["drawer_q"], state["drawer_qmin"], state["drawer_qmax"]
    if opening:  # to the limit and a little past (the limit stops the drawer)
        return handle + (qmax - q + 0.02) * d, -1.0, "pull"
    return handle - (q - qmin + 0.02) * d, -1.0, "push"


def fetch_oracle(state: dict) -> tuple[np.ndarray, float, str]:
    """(TCP waypoint (3,) world, gripper command, phase) of a Fetch subtask; see the module doc."""
    sub = state["subtask"]
    if sub == "pick":
        return _pick(state)
    if sub == "place":
        return _place(state)
    if sub in ("open", "close"):
        return _drawer(state, sub == "open")
    raise ValueError(f"unknown Fetch subtask {sub!r}; expected one of {sorted(FETCH_PHASES)}")
