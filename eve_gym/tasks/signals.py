"""MS-HAB's per-step event signals (contact forces, grasp, goal, joint) on Panda ManiSkill3 tasks."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

__all__ = ["ARTICULATION_KEYS", "EventSignals"]

ARTICULATION_KEYS: tuple[str, ...] = (
    "articulation_open",
    "articulation_closed",
    "handle_active_joint_qpos",
    "handle_active_joint_qmin",
    "handle_active_joint_qmax",
)
"""The joint keys copied from ``info`` (the drawer tasks' ``evaluate()``) when ``articulation``."""

Target = str | Callable[[Any], Any]
Goal = str | Callable[[Any], torch.Tensor]


class EventSignals:
    """Computes the per-step signals that MS-HAB's event labeler reads, on any Panda tabletop task.

    The signals follow ``arth-shukla/mshab:mshab/envs/sequential_task.py`` (REFERENCE-NOTES §2.2),
    so their dict feeds :func:`eve_gym.ops.failure_modes.label_episode` once stacked over an
    episode. One call to :meth:`step` per env step, after ``env.step``; the contact forces are those
    of the last physics sub-step. On the CPU backend each contact query walks the scene's contact
    list, a few per step (cheap for tabletop scenes).

    Signals, each (B,) on the env device:

    * ``robot_force`` (float): sum over the robot's links except the two fingers of the norm of
      each link's net contact force, in newtons.
    * ``robot_cumulative_force`` (float): running sum of ``robot_force`` since the last
      :meth:`reset` of that row.
    * ``robot_target_pairwise_force`` (float): ``|F(left finger, target)| + |F(right finger,
      target)|``; MS-HAB's "contact" is ``> 0``.
    * ``is_grasped`` (bool): ``agent.is_grasping(target, max_angle=30)``.
    * ``obj_at_goal`` (bool, only with ``goal``): ``||p_target - p_goal|| <= goal_radius``.
    * with ``articulation=True``, the keys of ``ARTICULATION_KEYS``, copied from ``info``.

    It holds no wrapper and touches no ``info["eve"]`` key: a caller (a wrapper, a test) decides
    where the signals go.

    Args:
        target: The object the robot manipulates: the name of an attribute of the unwrapped env
            (``"cube"`` on PickCube-v1, ``"drawer"`` on the drawer tasks), else of an actor in
            ``scene.actors``; or a callable ``env -> Actor | Link`` (given the unwrapped env).
        goal: Optional goal, which enables ``obj_at_goal``: a callable ``unwrapped env -> (B, 3)``
            goal position, or the name of an env attribute (an actor) whose position is the goal.
        articulation: Copy the joint keys from ``info`` (the env must put them there).
        goal_radius: Radius in metres of the goal sphere (MS-HAB's 0.15 by default), a float or a
            callable ``unwrapped env -> float | (B,) tensor`` for a task-specific radius.

    Example:
        >>> signals = EventSignals("cube", goal=lambda env: env.goal_site.pose.p)
        >>> signals.goal_radius
        0.15
    """

    def __init__(
        self,
        target: Target,
        goal: Goal | None = None,
        articulation: bool = False,
        goal_radius: float | Callable[[Any], Any] = 0.15,
    ) -> None:
        if not (isinstance(target, str) or callable(target)):
            raise TypeError(f"`target` must be a str or a callable env -> Actor, got {target!r}")
        if goal is not None and not (isinstance(goal, str) or callable(goal)):
            raise TypeError(f"`goal` must be None, a str or a callable env -> (B, 3), got {goal!r}")
        if not callable(goal_radius) and not float(goal_radius) > 0:
            raise ValueError(f"`goal_radius` must be > 0 or a callable, got {goal_radius!r}")
        self.target = target
        self.goal = goal
        self.articulation = bool(articulation)
        self.goal_radius = goal_radius if callable(goal_radius) else float(goal_radius)
        self._cumulative: torch.Tensor | None = None
        self._pending_reset: torch.Tensor | None = None
        self._link_names: dict[int, list[str]] = {}

    def reset(self, env_idx: torch.Tensor | None = None) -> None:
        """Zeroes the cumulative force of all rows, or of the rows in ``env_idx``.

        Call it after ``env.reset`` (full or partial). Rows not in ``env_idx`` keep their sums.
        """
        if env_idx is None or self._cumulative is None:
            self._cumulative = None
            return
        idx = torch.as_tensor(env_idx, device=self._cumulative.device).long().reshape(-1)
        self._cumulative[idx] = 0.0

    def step(self, env: Any, info: dict[str, Any] | None = None) -> dict[str, torch.Tensor]:
        """Computes this step's signals.

        Args:
            env: The env (wrapped or not); only ``env.unwrapped`` is read.
            info: This step's ``info`` from ``env.step``; needed with ``articulation=True``.

        Returns:
            Signal name -> (B,) tensor, as listed in the class docstring.

        Raises:
            ValueError: If ``articulation`` is set and ``info`` lacks a joint key.
        """
        base = env.unwrapped
        agent, scene = base.agent, base.scene
        target = self._resolve_target(base)

        net = agent.robot.get_net_contact_forces(self._non_finger_links(agent))  # (B, L, 3)
        robot_force = torch.linalg.norm(net.float(), dim=-1).sum(dim=-1).to(base.device)
        if self._cumulative is None or self._cumulative.shape != robot_force.shape:
            self._cumulative = torch.zeros_like(robot_force)
        self._cumulative = self._cumulative + robot_force

        pair = sum(
            torch.linalg.norm(scene.get_pairwise_contact_forces(finger, target).float(), dim=-1)
            for finger in (agent.finger1_link, agent.finger2_link)
        )
        signals = {
            "robot_force": robot_force,
            "robot_cumulative_force": self._cumulative.clone(),
            "robot_target_pairwise_force": pair.to(base.device),
            "is_grasped": agent.is_grasping(target, max_angle=30).to(base.device),
        }
        if self.goal is not None:
            radius = self.goal_radius(base) if callable(self.goal_radius) else self.goal_radius
            goal = getattr(base, self.goal).pose.p if isinstance(self.goal, str) else self.goal(base)
            distance = torch.linalg.norm(target.pose.p - torch.as_tensor(goal, device=base.device), dim=-1)
            signals["obj_at_goal"] = distance <= torch.as_tensor(radius, device=distance.device)
        if self.articulation:
            signals.update(self._articulation_signals(info))
        return signals

    # ------------------------------------------------------------------------------------------

    def _resolve_target(self, base: Any) -> Any:
        if callable(self.target):
            return self.target(base)
        if hasattr(base, self.target):
            return getattr(base, self.target)
        actors = base.scene.actors
        if self.target in actors:
            return actors[self.target]
        raise ValueError(f"`target` {self.target!r} is neither an env attribute nor a scene actor")

    def _non_finger_links(self, agent: Any) -> list[str]:
        """Names of the robot's links other than the two fingers (cached per robot)."""
        key = id(agent.robot)
        if key not in self._link_names:
            fingers = {agent.finger1_link.name, agent.finger2_link.name}
            self._link_names[key] = [name for name in agent.robot.links_map if name not in fingers]
        return self._link_names[key]

    def _articulation_signals(self, info: dict[str, Any] | None) -> dict[str, torch.Tensor]:
        if info is None:
            raise ValueError("`info` is needed with articulation=True (the joint keys come from it)")
        missing = [key for key in ARTICULATION_KEYS if key not in info]
        if missing:
            raise ValueError(f"`info` lacks the articulation key(s) {missing}")
        return {key: torch.as_tensor(info[key]).reshape(-1) for key in ARTICULATION_KEYS}
