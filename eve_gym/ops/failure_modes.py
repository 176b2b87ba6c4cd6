"""Per-episode success/failure labels for the MS-HAB subtasks, from per-step event signals.

This module reproduces the event-based labeler of MS-HAB (Shukla et al., ManiSkill-HAB),
``get_episode_label_and_events`` in ``arth-shukla/mshab:mshab/utils/label_dataset.py``, for the
subtasks ``"pick"``, ``"place"``, ``"open"`` and ``"close"``. It is pure numpy and runs on one
episode at a time, at the evaluation boundary (see ``info["eve"]["episode"]["failure_mode"]``).

How a label is computed:

1. Every per-step signal is read by truthiness (MS-HAB converts everything to float64 first, so
   any non-zero value, NaN included, is True). "Contact" means ``robot_target_pairwise_force > 0``.
2. Each signal is compared with its value on the previous step. The previous value of step 0 is
   False, except for the open task's ``closed`` and the close task's ``opened``, whose previous
   value of step 0 is True (an articulation that starts shut is not "closed" at step 0).
3. On each step the checks run in a fixed order (below); an event is appended only if it differs
   from the last appended event, so consecutive duplicates are dropped. Losing contact, losing
   success and collisions never enter the event list (MS-HAB keeps them only in a verbose log,
   which is not reproduced here), so regaining a lost success, or touching twice, adds nothing.
4. ``exceeded_cumulative_force_limit`` is appended once, on the first step with
   ``robot_cumulative_force >= limit``.
5. The label is chosen from the event list by the per-subtask rules of MS-HAB, evaluated in its
   order (see :func:`label_episode`).

Order of checks within one step:

* pick: ``contact``, ``grasped``, ``dropped``, ``success``, limit.
* place: ``grasped``, ``obj_at_goal``, ``released_at_goal`` / ``released_outside_goal`` (the
  grasp is lost while the object is / is not at the goal on that step), ``obj_left_goal``,
  ``success``, limit.
* open: ``contact``, ``opened`` (``articulation_open`` rises), ``success``, limit,
  ``slightly_opened`` (``q > qmin + 0.1 (qmax - qmin)``), ``closed`` (not slightly open).
  So a one-step jump past both thresholds yields ``opened`` *before* ``slightly_opened``.
* close: ``contact``, ``closed`` (``articulation_closed`` rises), ``success``, limit,
  ``slightly_closed`` (``q < q[0] - 0.05 (qmax - qmin)``, relative to the initial position),
  ``opened`` (not slightly closed).

``qmin`` and ``qmax`` are averaged over the episode before the thresholds are applied.

Where the EVE paper's appendix tables and MS-HAB's code disagree, this module follows the code:

* **The open task's "closed" event.** The paper defines it as leaving the fully open state
  (``open_{t-1} and not open_t``). The code fires it when the joint falls back below the 10 %
  "slightly open" threshold (with True as the previous value of step 0). Partly closing a fully
  open door (say 0.47 to 0.3 with ``qmax = 0.5``) is "closed" for the paper but not here.
* **The "slightly opened" / "slightly closed" thresholds.** The paper gives no value; the code
  uses ``qmin + 0.1 (qmax - qmin)`` for open and ``q[0] - 0.05 (qmax - qmin)`` for close.
* **Success at exactly the force limit.** The paper counts ``C <= limit`` as within the limit and
  only ``C > limit`` as excessive. The code's limit event fires at ``C >= limit``, so an episode
  whose cumulative force reaches the limit exactly is labelled ``success_then_excessive_collisions``
  (if it ever succeeded) or ``excessive_collision_failure``.

Quirks of the code that are kept on purpose: a successful pick episode with fewer than three
events (e.g. ``[grasped, success]``) falls through to ``success_then_excessive_collisions``, and a
successful pick with exactly three events is ``straightforward_success`` even when one of them is
the limit event. The navigate labeler is not reproduced (its source was not available to check),
so ``"navigate"`` is rejected.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

__all__ = [
    "ALL_LABELS",
    "DEFAULT_CUMULATIVE_FORCE_LIMITS",
    "EXCEEDED_FORCE_LIMIT",
    "LABELS",
    "REQUIRED_KEYS",
    "SUCCESS_LABELS",
    "UNKNOWN_LABEL",
    "EpisodeEventRecorder",
    "code_label",
    "is_success_label",
    "label_code",
    "label_episode",
]

Subtask = Literal["pick", "place", "open", "close"]

EXCEEDED_FORCE_LIMIT = "exceeded_cumulative_force_limit"
"""Name of the event appended once when the cumulative robot force reaches the limit."""

UNKNOWN_LABEL = "unknown"
"""Label of code -1: no label (the episode has not ended, or it was not classified)."""

DEFAULT_CUMULATIVE_FORCE_LIMITS: dict[str, float] = {
    "pick": 5000.0,
    "place": 7500.0,
    "open": 10000.0,
    "close": 10000.0,
}
"""MS-HAB's ``robot_cumulative_force_limit`` per subtask, in newtons."""

REQUIRED_KEYS: dict[str, tuple[str, ...]] = {
    "pick": ("is_grasped", "robot_target_pairwise_force", "robot_cumulative_force"),
    "place": ("is_grasped", "obj_at_goal", "robot_cumulative_force"),
    "open": (
        "articulation_open",
        "robot_target_pairwise_force",
        "robot_cumulative_force",
        "handle_active_joint_qpos",
        "handle_active_joint_qmin",
        "handle_active_joint_qmax",
    ),
    "close": (
        "articulation_closed",
        "robot_target_pairwise_force",
        "robot_cumulative_force",
        "handle_active_joint_qpos",
        "handle_active_joint_qmin",
        "handle_active_joint_qmax",
    ),
}
"""The ``infos`` keys each subtask reads (``robot_force`` only feeds MS-HAB's verbose log)."""

LABELS: dict[str, tuple[str, ...]] = {
    "pick": (
        "straightforward_success",
        "winding_success",
        "success_then_drop",
        "success_then_excessive_collisions",
        "excessive_collision_failure",
        "mobility_failure",
        "cant_grasp_failure",
        "drop_failure",
        "too_slow_failure",
    ),
    "place": (
        "placed_in_goal_success",
        "dropped_to_goal_success",
        "dubious_success",
        "winding_success",
        "success_then_excessive_collisions",
        "excessive_collision_failure",
        "didnt_grasp_failure",
        "didnt_reach_goal_failure",
        "place_in_goal_failure",
        "drop_to_goal_failure",
        "wont_let_go_failure",
        "too_slow_failure",
    ),
    "open": (
        "open_success",
        "dubious_success",
        "success_then_excessive_collisions",
        "excessive_collision_failure",
        "cant_reach_articulation_failure",
        "closed_after_open_failure",
        "slightly_open_failure",
        "too_slow_failure",
        "cant_open_failure",
    ),
    "close": (
        "closed_success",
        "dubious_success",
        "success_then_excessive_collisions",
        "excessive_collision_failure",
        "cant_reach_articulation_failure",
        "open_after_closing_failure",
        "slightly_closed_failure",
        "too_slow_failure",
        "cant_close_failure",
    ),
}
"""The labels each subtask can produce, successes first."""

# NOTE: codes are positions in this tuple; append new labels at the end so old logs stay valid.
ALL_LABELS: tuple[str, ...] = tuple(dict.fromkeys(lab for labs in LABELS.values() for lab in labs))
"""Every label once, in first-seen order over ``LABELS``; a label's code is its index."""

SUCCESS_LABELS: frozenset[str] = frozenset(
    {
        "straightforward_success",
        "winding_success",
        "success_then_drop",
        "success_then_excessive_collisions",
        "placed_in_goal_success",
        "dropped_to_goal_success",
        "dubious_success",
        "open_success",
        "closed_success",
    }
)
"""Labels given to episodes that succeeded on at least one step (MS-HAB's ``success.any()``)."""

_CODES: dict[str, int] = {label: code for code, label in enumerate(ALL_LABELS)}


def label_code(label: str | None) -> int:
    """Returns the stable integer code of a label, -1 for no label.

    Args:
        label: A label from ``ALL_LABELS``, or ``None`` / ``UNKNOWN_LABEL`` for no label.

    Returns:
        The index of ``label`` in ``ALL_LABELS``, or -1.

    Raises:
        ValueError: If ``label`` is not a known label.

    Example:
        >>> label_code("straightforward_success")
        0
        >>> code_label(label_code("cant_open_failure"))
        'cant_open_failure'
        >>> label_code(None)
        -1
    """
    if label is None or label == UNKNOWN_LABEL:
        return -1
    try:
        return _CODES[label]
    except KeyError:
        raise ValueError(f"`label` must be one of ALL_LABELS, got {label!r}") from None


def code_label(code: int) -> str:
    """Returns the label of an integer code; -1 gives ``UNKNOWN_LABEL``.

    Args:
        code: An index into ``ALL_LABELS``, or -1.

    Returns:
        The label string.

    Raises:
        ValueError: If ``code`` is neither -1 nor a valid index.

    Example:
        >>> code_label(-1)
        'unknown'
        >>> code_label(label_code("wont_let_go_failure"))
        'wont_let_go_failure'
    """
    code = int(code)
    if code == -1:
        return UNKNOWN_LABEL
    if not 0 <= code < len(ALL_LABELS):
        raise ValueError(f"`code` must be -1 or in [0, {len(ALL_LABELS)}), got {code}")
    return ALL_LABELS[code]


def is_success_label(label: str) -> bool:
    """Tells whether a label belongs to an episode that succeeded at some step.

    ``dubious_success``, ``success_then_drop`` and ``success_then_excessive_collisions`` count as
    successes, as in MS-HAB, where they sit in the ``success.any()`` branch.

    Args:
        label: A label from ``ALL_LABELS`` or ``UNKNOWN_LABEL``.

    Returns:
        True for the success-branch labels, False otherwise.

    Raises:
        ValueError: If ``label`` is not a known label.

    Example:
        >>> is_success_label("success_then_drop"), is_success_label("drop_failure")
        (True, False)
    """
    label_code(label)
    return label in SUCCESS_LABELS


def label_episode(
    subtask: Subtask,
    success: Sequence[bool] | np.ndarray,
    infos: Mapping[str, Any],
    *,
    cumulative_force_limit: float | None = None,
) -> tuple[str, list[str]]:
    """Labels one MS-HAB subtask episode from its per-step signals, as MS-HAB's labeler does.

    Decision rules, in evaluation order (``last(e)`` is the position of the last ``e`` in the
    event list, -1 if absent; "limit" means the limit event is present):

    * pick, succeeded: exactly 3 events: ``straightforward_success``; more than 3 ending in
      ``success``: ``winding_success``; more than 3 and no limit: ``success_then_drop``; otherwise
      ``success_then_excessive_collisions``. Failed: limit: ``excessive_collision_failure``; no
      events: ``mobility_failure``; one event: ``cant_grasp_failure``; ``dropped`` present and the
      last event is not ``grasped``: ``drop_failure``; otherwise ``too_slow_failure``.
    * place, succeeded: limit: ``success_then_excessive_collisions``;
      ``last(obj_at_goal) < last(obj_left_goal)``: ``dubious_success``; at most 4 events and
      (``released_at_goal`` present or at goal on step 0): ``placed_in_goal_success``; at most 4
      events: ``dropped_to_goal_success``; otherwise ``winding_success``. Failed: limit; no events:
      ``didnt_grasp_failure``; never at goal: ``didnt_reach_goal_failure``; then, if the object
      left the goal after last reaching it, ``place_in_goal_failure`` when (at most 2 events and at
      goal on step 0) or the last release was at the goal and after the last grasp, or
      ``drop_to_goal_failure`` for the same with "outside" / "not at goal on step 0"; then
      ``wont_let_go_failure`` if the last grasp follows both kinds of release; else
      ``too_slow_failure``.
    * open, succeeded: limit; ``last(closed) > last(opened)``: ``dubious_success``; else
      ``open_success``. Failed: limit; no ``contact``: ``cant_reach_articulation_failure``;
      ``closed`` after both ``opened`` and ``slightly_opened``: ``closed_after_open_failure``;
      ``last(slightly_opened) > last(opened)``: ``slightly_open_failure``; ``opened`` present:
      ``too_slow_failure``; else ``cant_open_failure``.
    * close mirrors open with ``closed`` / ``slightly_closed`` / ``opened``:
      ``closed_success``, ``dubious_success``, ``cant_reach_articulation_failure``,
      ``open_after_closing_failure``, ``slightly_closed_failure`` (after both ``closed`` and
      ``opened``), ``too_slow_failure`` (``closed`` present), ``cant_close_failure``.

    Args:
        subtask: ``"pick"``, ``"place"``, ``"open"`` or ``"close"``.
        success: (T,) per-step success flags, the reset step excluded.
        infos: Per-step signals under MS-HAB's info keys, each (T,) (the reset step excluded);
            ``handle_active_joint_qmin`` / ``qmax`` may also be scalars. Only the keys in
            ``REQUIRED_KEYS[subtask]`` are read; others are ignored.
        cumulative_force_limit: Limit in newtons on ``robot_cumulative_force``; ``None`` uses
            ``DEFAULT_CUMULATIVE_FORCE_LIMITS[subtask]``. Change it only if the env used another.

    Returns:
        ``(label, events)``: the label, one of ``LABELS[subtask]``, and the event list it was
        chosen from.

    Raises:
        ValueError: If ``subtask`` is unknown, a required key is missing, the episode is empty,
            an array is not (T,), or the limit is not a positive number.

    Example:
        >>> import numpy as np
        >>> infos = {
        ...     "robot_target_pairwise_force": np.array([0.0, 2.0, 2.0, 2.0]),
        ...     "is_grasped": np.array([False, False, True, True]),
        ...     "robot_cumulative_force": np.array([0.0, 10.0, 20.0, 30.0]),
        ... }
        >>> label_episode("pick", [False, False, False, True], infos)
        ('straightforward_success', ['contact', 'grasped', 'success'])
    """
    if subtask not in REQUIRED_KEYS:
        raise ValueError(f"`subtask` must be one of {tuple(REQUIRED_KEYS)}, got {subtask!r}")
    missing = [key for key in REQUIRED_KEYS[subtask] if key not in infos]
    if missing:
        raise ValueError(f"`infos` lacks key(s) {missing} needed by subtask {subtask!r}")
    if cumulative_force_limit is None:
        cumulative_force_limit = DEFAULT_CUMULATIVE_FORCE_LIMITS[subtask]
    limit = float(cumulative_force_limit)
    if not limit > 0:
        raise ValueError(f"`cumulative_force_limit` must be > 0, got {cumulative_force_limit}")

    succ = _as_flags(success, "success")
    steps = len(succ)
    if steps == 0:
        raise ValueError("`success` must hold at least one step, got an empty episode")
    signals = {key: _per_step(infos[key], key, steps) for key in REQUIRED_KEYS[subtask]}
    exceeded = signals["robot_cumulative_force"] >= limit
    checks, decide = _SUBTASKS[subtask]
    events = _extract_events(checks(succ, signals, exceeded))
    return decide(events, bool(succ.any()), signals), events


class EpisodeEventRecorder:
    """Accumulates the per-step signals of one episode and labels it at the end.

    Each ``append`` takes the step's success flag and its MS-HAB signals as keyword arguments
    (scalars); every step must carry the same signal names.

    Example:
        >>> rec = EpisodeEventRecorder()
        >>> for grasped, succ in [(False, False), (True, False), (True, True)]:
        ...     rec.append(succ, is_grasped=grasped, robot_target_pairwise_force=1.0,
        ...                robot_cumulative_force=0.0)
        >>> len(rec)
        3
        >>> rec.label("pick")
        ('straightforward_success', ['contact', 'grasped', 'success'])
    """

    def __init__(self) -> None:
        """Creates an empty recorder."""
        self._success: list[bool] = []
        self._signals: dict[str, list[Any]] = {}

    def __len__(self) -> int:
        """Returns the number of recorded steps."""
        return len(self._success)

    def append(self, success: bool, **signals: Any) -> None:
        """Records one step.

        Args:
            success: Whether the subtask counts as solved on this step.
            **signals: This step's signals under MS-HAB's info keys (e.g. ``is_grasped=True``).

        Raises:
            ValueError: If the signal names differ from those of the first step.
        """
        if self._success and signals.keys() != self._signals.keys():
            expected, got = sorted(self._signals), sorted(signals)
            raise ValueError(f"signals must match the first step's {expected}, got {got}")
        if not self._success:
            self._signals = {key: [] for key in signals}
        self._success.append(bool(success))
        for key, value in signals.items():
            self._signals[key].append(value)

    def reset(self) -> None:
        """Forgets every recorded step."""
        self._success.clear()
        self._signals = {}

    def label(
        self, subtask: Subtask, *, cumulative_force_limit: float | None = None
    ) -> tuple[str, list[str]]:
        """Labels the recorded episode with :func:`label_episode`.

        Args:
            subtask: ``"pick"``, ``"place"``, ``"open"`` or ``"close"``.
            cumulative_force_limit: As in :func:`label_episode`.

        Returns:
            ``(label, events)``, as :func:`label_episode` returns them.
        """
        infos = {key: np.asarray(values) for key, values in self._signals.items()}
        return label_episode(
            subtask,
            np.asarray(self._success, dtype=bool),
            infos,
            cumulative_force_limit=cumulative_force_limit,
        )


# ---------------------------------------------------------------------------------------------
# Event extraction.

_Checks = list[tuple[str, np.ndarray]]
_Signals = dict[str, np.ndarray]


def _as_flags(values: Any, name: str) -> np.ndarray:
    """Converts to a 1-D bool array by truthiness (NaN is True, as in MS-HAB)."""
    array = np.asarray(values)
    if array.ndim != 1:
        raise ValueError(f"`{name}` must be 1-D (T,), got shape {array.shape}")
    return array.astype(bool)


def _per_step(values: Any, key: str, steps: int) -> np.ndarray:
    """Checks that an info entry is (T,) (or a scalar, for the joint limits) and returns it."""
    array = np.asarray(values, dtype=np.float64)
    if array.ndim == 0 and key in ("handle_active_joint_qmin", "handle_active_joint_qmax"):
        return array
    if array.shape != (steps,):
        raise ValueError(f"`infos[{key!r}]` must have shape ({steps},), got {array.shape}")
    return array


def _rises(flags: np.ndarray, *, before: bool = False) -> np.ndarray:
    """Steps where ``flags`` turns True; ``before`` is the value assumed before step 0."""
    previous = np.concatenate([[before], flags[:-1]])
    return flags & ~previous


def _falls(flags: np.ndarray) -> np.ndarray:
    """Steps where ``flags`` turns False (False assumed before step 0)."""
    previous = np.concatenate([[False], flags[:-1]])
    return previous & ~flags


def _extract_events(checks: _Checks) -> list[str]:
    """Walks the steps, running ``checks`` in order, and appends events without repeats."""
    events: list[str] = []
    steps = len(checks[0][1])
    for step in range(steps):
        for name, fired in checks:
            if not fired[step]:
                continue
            if name == EXCEEDED_FORCE_LIMIT and name in events:
                continue
            if not events or events[-1] != name:
                events.append(name)
    return events


def _last(events: list[str], name: str) -> int:
    """Position of the last ``name`` in ``events``, -1 if absent."""
    for i in range(len(events) - 1, -1, -1):
        if events[i] == name:
            return i
    return -1


def _contacts(signals: _Signals) -> np.ndarray:
    return signals["robot_target_pairwise_force"] > 0


def _joint_range(signals: _Signals) -> tuple[float, float]:
    """Episode means of the active joint's lower limit and range."""
    qmin = float(np.mean(signals["handle_active_joint_qmin"]))
    qmax = float(np.mean(signals["handle_active_joint_qmax"]))
    return qmin, qmax - qmin


# ---------------------------------------------------------------------------------------------
# Pick.


def _pick_checks(succ: np.ndarray, signals: _Signals, exceeded: np.ndarray) -> _Checks:
    grasped = signals["is_grasped"].astype(bool)
    return [
        ("contact", _rises(_contacts(signals))),
        ("grasped", _rises(grasped)),
        ("dropped", _falls(grasped)),
        ("success", _rises(succ)),
        (EXCEEDED_FORCE_LIMIT, exceeded),
    ]


def _pick_label(events: list[str], succeeded: bool, signals: _Signals) -> str:
    n = len(events)
    limit = EXCEEDED_FORCE_LIMIT in events
    if succeeded:
        if n == 3:
            return "straightforward_success"
        if n > 3 and events[-1] == "success":
            return "winding_success"
        if n > 3 and not limit:
            return "success_then_drop"
        # NOTE: also reached by successes with fewer than 3 events, as in MS-HAB.
        return "success_then_excessive_collisions"
    if limit:
        return "excessive_collision_failure"
    if n == 0:
        return "mobility_failure"
    if n == 1:
        return "cant_grasp_failure"
    if "dropped" in events and events[-1] != "grasped":
        return "drop_failure"
    return "too_slow_failure"


# ---------------------------------------------------------------------------------------------
# Place.


def _place_checks(succ: np.ndarray, signals: _Signals, exceeded: np.ndarray) -> _Checks:
    grasped = signals["is_grasped"].astype(bool)
    at_goal = signals["obj_at_goal"].astype(bool)
    released = _falls(grasped)
    return [
        ("grasped", _rises(grasped)),
        ("obj_at_goal", _rises(at_goal)),
        ("released_at_goal", released & at_goal),
        ("released_outside_goal", released & ~at_goal),
        ("obj_left_goal", _falls(at_goal)),
        ("success", _rises(succ)),
        (EXCEEDED_FORCE_LIMIT, exceeded),
    ]


def _place_label(events: list[str], succeeded: bool, signals: _Signals) -> str:
    n = len(events)
    at_goal_first = bool(signals["obj_at_goal"][0])
    last_at, last_left = _last(events, "obj_at_goal"), _last(events, "obj_left_goal")
    if succeeded:
        if EXCEEDED_FORCE_LIMIT in events:
            return "success_then_excessive_collisions"
        if last_at < last_left:
            return "dubious_success"
        if n <= 4 and ("released_at_goal" in events or at_goal_first):
            return "placed_in_goal_success"
        if n <= 4 and ("released_outside_goal" in events or not at_goal_first):
            return "dropped_to_goal_success"
        return "winding_success"
    if EXCEEDED_FORCE_LIMIT in events:
        return "excessive_collision_failure"
    if n == 0:
        return "didnt_grasp_failure"
    if "obj_at_goal" not in events:
        return "didnt_reach_goal_failure"
    last_grasp = _last(events, "grasped")
    last_in, last_out = _last(events, "released_at_goal"), _last(events, "released_outside_goal")
    left_after_reaching = last_left > last_at
    placed = (n <= 2 and at_goal_first) or (last_in > last_out and last_in > last_grasp)
    if placed and left_after_reaching:
        return "place_in_goal_failure"
    dropped = (n <= 2 and not at_goal_first) or (last_out > last_in and last_out > last_grasp)
    if dropped and left_after_reaching:
        return "drop_to_goal_failure"
    if last_grasp > last_in and last_grasp > last_out:
        return "wont_let_go_failure"
    return "too_slow_failure"


# ---------------------------------------------------------------------------------------------
# Open and close.


def _articulation_checks(succ: np.ndarray, signals: _Signals, exceeded: np.ndarray, *, goal: str, goal_signal: str,
                         away: str, partly: np.ndarray, partly_name: str) -> _Checks:
    """Open and close share MS-HAB's events: contact, the goal state reached (``signals[goal_signal]``), success,
    excessive force, the joint ``partly`` moved the goal's way, and back ``away`` from it (when ``partly`` ends)."""
    return [
        ("contact", _rises(_contacts(signals))),
        (goal, _rises(signals[goal_signal].astype(bool))),
        ("success", _rises(succ)),
        (EXCEEDED_FORCE_LIMIT, exceeded),
        (partly_name, _rises(partly)),
        (away, _rises(~partly, before=True)),
    ]


def _open_checks(succ: np.ndarray, signals: _Signals, exceeded: np.ndarray) -> _Checks:
    qmin, span = _joint_range(signals)
    slightly_open = signals["handle_active_joint_qpos"] > qmin + 0.1 * span
    return _articulation_checks(succ, signals, exceeded, goal="opened", goal_signal="articulation_open", away="closed",
                                partly=slightly_open, partly_name="slightly_opened")


def _close_checks(succ: np.ndarray, signals: _Signals, exceeded: np.ndarray) -> _Checks:
    _, span = _joint_range(signals)
    qpos = signals["handle_active_joint_qpos"]
    slightly_closed = qpos < qpos[0] - 0.05 * span
    return _articulation_checks(succ, signals, exceeded, goal="closed", goal_signal="articulation_closed",
                                away="opened", partly=slightly_closed, partly_name="slightly_closed")


def _articulation_label(events: list[str], succeeded: bool, *, goal: str, away: str, partly_name: str,
                        labels: tuple[str, str, str, str], partly_needs_after_away: bool) -> str:
    """MS-HAB's open / close labels as one decision list. ``labels``: (success, reversed after reaching the goal,
    partly done, never done) failure names. The two differ by names and by one test: a close counts as partly
    done only when its partial close came after the last re-opening too (``partly_needs_after_away``), an open
    whenever its partial open came after the last full open."""
    success, reversed_, partly, never = labels
    last_goal, last_away, last_partly = _last(events, goal), _last(events, away), _last(events, partly_name)
    if succeeded:
        if EXCEEDED_FORCE_LIMIT in events:
            return "success_then_excessive_collisions"
        return "dubious_success" if last_away > last_goal else success
    if EXCEEDED_FORCE_LIMIT in events:
        return "excessive_collision_failure"
    if "contact" not in events:
        return "cant_reach_articulation_failure"
    if last_away > last_goal and last_away > last_partly:
        return reversed_
    if last_partly > last_goal and (not partly_needs_after_away or last_partly > last_away):
        return partly
    if goal in events:
        return "too_slow_failure"
    return never


def _open_label(events: list[str], succeeded: bool, signals: _Signals) -> str:
    return _articulation_label(events, succeeded, goal="opened", away="closed", partly_name="slightly_opened",
                               labels=("open_success", "closed_after_open_failure", "slightly_open_failure",
                                       "cant_open_failure"), partly_needs_after_away=False)


def _close_label(events: list[str], succeeded: bool, signals: _Signals) -> str:
    return _articulation_label(events, succeeded, goal="closed", away="opened", partly_name="slightly_closed",
                               labels=("closed_success", "open_after_closing_failure", "slightly_closed_failure",
                                       "cant_close_failure"), partly_needs_after_away=True)


_SUBTASKS = {
    "pick": (_pick_checks, _pick_label),
    "place": (_place_checks, _place_label),
    "open": (_open_checks, _open_label),
    "close": (_close_checks, _close_label),
}
