"""Tests for eve_gym.ops.failure_modes, pinned against MS-HAB's labeler.

Expected labels and events follow ``get_episode_label_and_events`` in
``arth-shukla/mshab:mshab/utils/label_dataset.py`` (traced by hand on each sequence).
"""

from __future__ import annotations

import numpy as np
import pytest

from eve_gym.ops.failure_modes import (
    ALL_LABELS,
    DEFAULT_CUMULATIVE_FORCE_LIMITS,
    EXCEEDED_FORCE_LIMIT,
    LABELS,
    REQUIRED_KEYS,
    SUCCESS_LABELS,
    UNKNOWN_LABEL,
    EpisodeEventRecorder,
    code_label,
    is_success_label,
    label_code,
    label_episode,
)

LIMIT = "exceeded_cumulative_force_limit"


def _episode(
    subtask, *, success, force=None, grasp=None, goal=None, flag=None, qpos=None, cum=None
):
    """Builds ``(success, infos)`` from short per-step lists (0/1 or floats).

    ``force`` is robot_target_pairwise_force, ``grasp`` is_grasped, ``goal`` obj_at_goal, ``flag``
    articulation_open (open) or articulation_closed (close), ``qpos`` the joint position with
    qmin = 0 and qmax = 1, ``cum`` robot_cumulative_force (zeros when omitted).
    """
    steps = len(success)
    zeros = [0] * steps
    infos = {
        "robot_cumulative_force": np.asarray(cum if cum is not None else zeros, dtype=float),
        "robot_force": np.zeros(steps),
    }
    if subtask in ("pick", "open", "close"):
        infos["robot_target_pairwise_force"] = np.asarray(
            force if force is not None else zeros, float
        )
    if subtask in ("pick", "place"):
        infos["is_grasped"] = np.asarray(grasp if grasp is not None else zeros, dtype=bool)
    if subtask == "place":
        infos["obj_at_goal"] = np.asarray(goal if goal is not None else zeros, dtype=bool)
    if subtask in ("open", "close"):
        key = "articulation_open" if subtask == "open" else "articulation_closed"
        infos[key] = np.asarray(flag if flag is not None else zeros, dtype=bool)
        infos["handle_active_joint_qpos"] = np.asarray(qpos, dtype=float)
        infos["handle_active_joint_qmin"] = np.zeros(steps)
        infos["handle_active_joint_qmax"] = np.ones(steps)
    return np.asarray(success, dtype=bool), infos


P, L = 5000.0, 7500.0  # pick / place limits
A = 10000.0  # open / close limit

# (subtask, label, expected events, episode kwargs)
CASES = [
    # --- pick
    (
        "pick",
        "straightforward_success",
        ["contact", "grasped", "success"],
        {"success": [0, 0, 0, 1], "force": [0, 1, 1, 1], "grasp": [0, 0, 1, 1]},
    ),
    (
        "pick",
        "winding_success",
        ["contact", "grasped", "dropped", "grasped", "success"],
        {"success": [0, 0, 0, 0, 1], "force": [1, 1, 1, 1, 1], "grasp": [0, 1, 0, 1, 1]},
    ),
    (
        "pick",
        "success_then_drop",
        ["contact", "grasped", "success", "dropped"],
        {"success": [0, 0, 1, 0], "force": [1, 1, 1, 1], "grasp": [0, 1, 1, 0]},
    ),
    (
        "pick",
        "success_then_excessive_collisions",
        ["contact", "grasped", "success", LIMIT],
        {
            "success": [0, 0, 1, 1],
            "force": [1, 1, 1, 1],
            "grasp": [0, 1, 1, 1],
            "cum": [0, 0, 0, P],
        },
    ),
    (
        "pick",
        "excessive_collision_failure",
        ["contact", "grasped", LIMIT],
        {"success": [0, 0, 0], "force": [1, 1, 1], "grasp": [0, 1, 1], "cum": [0, 0, P + 1]},
    ),
    ("pick", "mobility_failure", [], {"success": [0, 0, 0]}),
    ("pick", "cant_grasp_failure", ["contact"], {"success": [0, 0, 0], "force": [0, 1, 0]}),
    (
        "pick",
        "drop_failure",
        ["contact", "grasped", "dropped"],
        {"success": [0, 0, 0], "force": [1, 1, 1], "grasp": [0, 1, 0]},
    ),
    (
        "pick",
        "too_slow_failure",
        ["contact", "grasped"],
        {"success": [0, 0, 0], "force": [1, 1, 1], "grasp": [0, 1, 1]},
    ),
    # --- place
    (
        "place",
        "placed_in_goal_success",
        ["grasped", "obj_at_goal", "released_at_goal", "success"],
        {"success": [0, 0, 0, 1], "grasp": [1, 1, 0, 0], "goal": [0, 1, 1, 1]},
    ),
    (
        "place",
        "dropped_to_goal_success",
        ["grasped", "released_outside_goal", "obj_at_goal", "success"],
        {"success": [0, 0, 1], "grasp": [1, 0, 0], "goal": [0, 0, 1]},
    ),
    (
        "place",
        "dubious_success",
        ["grasped", "obj_at_goal", "released_at_goal", "success", "obj_left_goal"],
        {"success": [0, 0, 1, 0], "grasp": [1, 0, 0, 0], "goal": [0, 1, 1, 0]},
    ),
    (
        "place",
        "winding_success",
        [
            "grasped",
            "released_outside_goal",
            "grasped",
            "obj_at_goal",
            "released_at_goal",
            "success",
        ],
        {"success": [0, 0, 0, 0, 0, 1], "grasp": [1, 0, 1, 1, 0, 0], "goal": [0, 0, 0, 1, 1, 1]},
    ),
    (
        "place",
        "success_then_excessive_collisions",
        ["grasped", "obj_at_goal", "released_at_goal", "success", LIMIT],
        {
            "success": [0, 0, 0, 1, 1],
            "grasp": [1, 1, 0, 0, 0],
            "goal": [0, 1, 1, 1, 1],
            "cum": [0, 0, 0, 0, L],
        },
    ),
    (
        "place",
        "excessive_collision_failure",
        ["grasped", LIMIT],
        {"success": [0, 0], "grasp": [1, 1], "cum": [0, L]},
    ),
    ("place", "didnt_grasp_failure", [], {"success": [0, 0]}),
    (
        "place",
        "didnt_reach_goal_failure",
        ["grasped", "released_outside_goal"],
        {"success": [0, 0], "grasp": [1, 0]},
    ),
    (
        "place",
        "place_in_goal_failure",
        ["grasped", "obj_at_goal", "released_at_goal", "obj_left_goal"],
        {"success": [0, 0, 0, 0], "grasp": [1, 1, 0, 0], "goal": [0, 1, 1, 0]},
    ),
    (
        "place",
        "drop_to_goal_failure",
        ["grasped", "released_outside_goal", "obj_at_goal", "obj_left_goal"],
        {"success": [0, 0, 0, 0], "grasp": [1, 0, 0, 0], "goal": [0, 0, 1, 0]},
    ),
    (
        "place",
        "wont_let_go_failure",
        ["grasped", "obj_at_goal"],
        {"success": [0, 0], "grasp": [1, 1], "goal": [0, 1]},
    ),
    (
        "place",
        "too_slow_failure",
        ["grasped", "obj_at_goal", "released_at_goal"],
        {"success": [0, 0, 0], "grasp": [1, 1, 0], "goal": [0, 1, 1]},
    ),
    # --- open (qmin 0, qmax 1: slightly open above 0.1)
    (
        "open",
        "open_success",
        ["contact", "slightly_opened", "opened", "success"],
        {
            "success": [0, 0, 0, 1],
            "force": [0, 1, 1, 1],
            "flag": [0, 0, 0, 1],
            "qpos": [0, 0.05, 0.5, 0.95],
        },
    ),
    (
        "open",
        "dubious_success",
        ["contact", "opened", "slightly_opened", "success", "closed"],
        {"success": [0, 1, 0], "force": [1, 1, 1], "flag": [1, 1, 0], "qpos": [0.95, 0.95, 0.05]},
    ),
    (
        "open",
        "success_then_excessive_collisions",
        ["contact", "opened", "success", LIMIT, "slightly_opened"],
        {"success": [0, 1], "force": [1, 1], "flag": [0, 1], "qpos": [0, 0.95], "cum": [0, A]},
    ),
    (
        "open",
        "excessive_collision_failure",
        ["contact", LIMIT],
        {"success": [0, 0], "force": [1, 1], "qpos": [0, 0], "cum": [0, A]},
    ),
    (
        "open",
        "cant_reach_articulation_failure",
        ["slightly_opened"],
        {"success": [0, 0], "qpos": [0, 0.5]},
    ),
    (
        "open",
        "closed_after_open_failure",
        ["contact", "opened", "slightly_opened", "closed"],
        {"success": [0, 0, 0], "force": [1, 1, 1], "flag": [0, 1, 0], "qpos": [0, 0.95, 0.05]},
    ),
    (
        "open",
        "slightly_open_failure",
        ["contact", "slightly_opened"],
        {"success": [0, 0], "force": [1, 1], "qpos": [0, 0.5]},
    ),
    (
        "open",
        "too_slow_failure",
        ["contact", "slightly_opened", "opened"],
        {"success": [0, 0, 0], "force": [1, 1, 1], "flag": [0, 0, 1], "qpos": [0, 0.5, 0.95]},
    ),
    (
        "open",
        "cant_open_failure",
        ["contact"],
        {"success": [0, 0], "force": [1, 0], "qpos": [0, 0.05]},
    ),
    # --- close (qmin 0, qmax 1: slightly closed below q[0] - 0.05)
    (
        "close",
        "closed_success",
        ["contact", "slightly_closed", "closed", "success"],
        {
            "success": [0, 0, 0, 1],
            "force": [0, 1, 1, 1],
            "flag": [0, 0, 0, 1],
            "qpos": [1, 1, 0.5, 0],
        },
    ),
    (
        "close",
        "dubious_success",
        ["contact", "closed", "success", "slightly_closed", "opened"],
        {"success": [0, 1, 0], "force": [1, 1, 1], "flag": [0, 1, 0], "qpos": [1, 0, 1]},
    ),
    (
        "close",
        "success_then_excessive_collisions",
        ["contact", "closed", "success", LIMIT, "slightly_closed"],
        {"success": [0, 1], "force": [1, 1], "flag": [0, 1], "qpos": [1, 0], "cum": [0, A]},
    ),
    (
        "close",
        "excessive_collision_failure",
        ["contact", LIMIT],
        {"success": [0, 0], "force": [1, 1], "qpos": [1, 1], "cum": [0, A]},
    ),
    (
        "close",
        "cant_reach_articulation_failure",
        ["slightly_closed"],
        {"success": [0, 0], "qpos": [1, 0.5]},
    ),
    (
        "close",
        "open_after_closing_failure",
        ["contact", "slightly_closed", "opened"],
        {"success": [0, 0, 0], "force": [1, 1, 1], "qpos": [1, 0.5, 1]},
    ),
    (
        "close",
        "slightly_closed_failure",
        ["contact", "slightly_closed"],
        {"success": [0, 0], "force": [1, 1], "qpos": [1, 0.5]},
    ),
    (
        "close",
        "too_slow_failure",
        ["contact", "slightly_closed", "closed"],
        {"success": [0, 0, 0], "force": [1, 1, 1], "flag": [0, 0, 1], "qpos": [1, 0.5, 0]},
    ),
    (
        "close",
        "cant_close_failure",
        ["contact"],
        {"success": [0, 0], "force": [1, 1], "qpos": [1, 0.98]},
    ),
]


@pytest.mark.parametrize(
    ("subtask", "label", "events", "kwargs"), CASES, ids=[f"{c[0]}-{c[1]}" for c in CASES]
)
def test_label_episode_every_label(subtask, label, events, kwargs):
    success, infos = _episode(subtask, **kwargs)
    assert label_episode(subtask, success, infos) == (label, events)


def test_label_episode_cases_cover_every_label():
    covered = {(c[0], c[1]) for c in CASES}
    assert covered == {(s, lab) for s, labs in LABELS.items() for lab in labs}


def test_label_episode_pick_two_event_success_quirk():
    # MS-HAB's final `else` catches successes with < 3 events.
    success, infos = _episode("pick", success=[0, 1], grasp=[1, 1])
    assert label_episode("pick", success, infos) == (
        "success_then_excessive_collisions",
        ["grasped", "success"],
    )
    success, infos = _episode("pick", success=[1, 1])
    assert label_episode("pick", success, infos) == (
        "success_then_excessive_collisions",
        ["success"],
    )


def test_label_episode_pick_three_events_with_limit_is_straightforward():
    success, infos = _episode("pick", success=[0, 1], force=[1, 1], cum=[0, P])
    assert label_episode("pick", success, infos) == (
        "straightforward_success",
        ["contact", "success", LIMIT],
    )


def test_label_episode_pick_grasp_at_step_zero_is_an_event():
    success, infos = _episode("pick", success=[0, 0], force=[1, 1], grasp=[1, 1])
    assert label_episode("pick", success, infos)[1] == ["contact", "grasped"]


def test_label_episode_place_at_goal_on_step_zero_counts():
    # obj_at_goal fires at step 0 (previous is False) and the `at goal on step 0` branch applies.
    success, infos = _episode("place", success=[0, 0], goal=[1, 0])
    assert label_episode("place", success, infos) == (
        "place_in_goal_failure",
        ["obj_at_goal", "obj_left_goal"],
    )


def test_label_episode_open_closed_not_fired_at_step_zero():
    # `closed` takes True as the previous value of step 0, so a shut start adds no event.
    success, infos = _episode("open", success=[0, 0], force=[1, 1], qpos=[0, 0])
    assert label_episode("open", success, infos)[1] == ["contact"]


def test_label_episode_open_slightly_opened_fires_at_step_zero():
    success, infos = _episode("open", success=[0, 0], force=[1, 1], qpos=[0.5, 0.5])
    assert label_episode("open", success, infos) == (
        "slightly_open_failure",
        ["contact", "slightly_opened"],
    )


def test_label_episode_close_opened_not_fired_at_step_zero():
    success, infos = _episode("close", success=[0, 0], force=[1, 1], qpos=[1, 1])
    assert label_episode("close", success, infos) == ("cant_close_failure", ["contact"])


def test_label_episode_open_jump_gives_opened_before_slightly_opened():
    success, infos = _episode("open", success=[0, 0], force=[1, 1], flag=[0, 1], qpos=[0, 0.95])
    label, events = label_episode("open", success, infos)
    assert events == ["contact", "opened", "slightly_opened"]
    assert label == "slightly_open_failure"  # not too_slow_failure: the order matters


def test_label_episode_close_jump_gives_closed_before_slightly_closed():
    success, infos = _episode("close", success=[0, 0], force=[1, 1], flag=[0, 1], qpos=[1, 0])
    assert label_episode("close", success, infos) == (
        "slightly_closed_failure",
        ["contact", "closed", "slightly_closed"],
    )


def test_label_episode_open_partial_close_from_open_is_not_closed():
    # Paper: leaving the fully open state is "closed"; code: only dropping below 10 % is.
    success, infos = _episode(
        "open", success=[0, 0, 0], force=[1, 1, 1], flag=[0, 1, 0], qpos=[0, 0.95, 0.6]
    )
    assert "closed" not in label_episode("open", success, infos)[1]


def test_label_episode_open_closed_after_only_slight_open():
    success, infos = _episode("open", success=[0, 0, 0], force=[1, 1, 1], qpos=[0, 0.5, 0.05])
    assert label_episode("open", success, infos) == (
        "closed_after_open_failure",
        ["contact", "slightly_opened", "closed"],
    )


def test_label_episode_open_averages_joint_limits():
    success, infos = _episode("open", success=[0, 0], force=[1, 1], qpos=[0, 0.15])
    infos["handle_active_joint_qmax"] = np.array([1.0, 3.0])  # mean 2: threshold 0.2
    assert label_episode("open", success, infos)[1] == ["contact"]
    infos["handle_active_joint_qmax"] = 1.0  # scalars are accepted
    assert label_episode("open", success, infos)[1] == ["contact", "slightly_opened"]


def test_label_episode_drops_consecutive_duplicates():
    # Lost contact never enters the list, so touching twice is one `contact`;
    # regaining a lost success adds nothing either.
    success, infos = _episode("pick", success=[0, 0, 0, 1, 0, 1], force=[1, 0, 1, 1, 1, 1])
    assert label_episode("pick", success, infos)[1] == ["contact", "success"]


def test_label_episode_keeps_non_consecutive_repeats():
    success, infos = _episode("pick", success=[0] * 5, force=[1] * 5, grasp=[0, 1, 0, 1, 0])
    assert label_episode("pick", success, infos) == (
        "drop_failure",
        ["contact", "grasped", "dropped", "grasped", "dropped"],
    )


@pytest.mark.parametrize("subtask", ["pick", "place", "open", "close"])
def test_label_episode_force_limit_reached_at_equality(subtask):
    limit = DEFAULT_CUMULATIVE_FORCE_LIMITS[subtask]
    extra = {"qpos": [1, 1]} if subtask in ("open", "close") else {}
    success, infos = _episode(subtask, success=[0, 0], cum=[0, limit], **extra)
    assert LIMIT in label_episode(subtask, success, infos)[1]
    success, infos = _episode(subtask, success=[0, 0], cum=[0, np.nextafter(limit, 0)], **extra)
    assert LIMIT not in label_episode(subtask, success, infos)[1]


def test_label_episode_success_exactly_at_limit_is_excessive():
    # Paper: C <= limit is within the limit; code: C >= limit is excessive.
    success, infos = _episode(
        "open", success=[0, 1], force=[1, 1], flag=[0, 1], qpos=[0.05, 0.05], cum=[0, A]
    )
    assert label_episode("open", success, infos)[0] == "success_then_excessive_collisions"


def test_label_episode_force_limit_event_appended_once():
    success, infos = _episode(
        "pick", success=[0] * 4, force=[0, 1, 1, 1], grasp=[0, 0, 1, 1], cum=[P, P, P, P]
    )
    assert label_episode("pick", success, infos) == (
        "excessive_collision_failure",
        [LIMIT, "contact", "grasped"],
    )


def test_label_episode_custom_force_limit():
    success, infos = _episode("pick", success=[0, 0], cum=[0, 10.0])
    assert label_episode("pick", success, infos)[0] == "mobility_failure"
    assert label_episode("pick", success, infos, cumulative_force_limit=10.0) == (
        "excessive_collision_failure",
        [LIMIT],
    )


def test_label_episode_nan_is_truthy():
    # MS-HAB reads float64 by truthiness, so NaN counts as True.
    success, infos = _episode("pick", success=[0, 0], force=[1, 1])
    infos["is_grasped"] = np.array([0.0, np.nan])
    assert label_episode("pick", success, infos)[1] == ["contact", "grasped"]


@pytest.mark.parametrize(
    ("subtask", "key"), [(s, k) for s, keys in REQUIRED_KEYS.items() for k in keys]
)
def test_label_episode_missing_key_raises(subtask, key):
    success, infos = _episode(subtask, success=[0, 0], qpos=[0, 0])
    del infos[key]
    with pytest.raises(ValueError, match=key):
        label_episode(subtask, success, infos)


def test_label_episode_ignores_keys_not_needed():
    success, infos = _episode("pick", success=[0, 0])
    del infos["robot_force"]
    infos["unrelated"] = "anything"
    assert label_episode("pick", success, infos)[0] == "mobility_failure"


@pytest.mark.parametrize("subtask", ["navigate", "Pick", ""])
def test_label_episode_unknown_subtask_raises(subtask):
    with pytest.raises(ValueError, match="`subtask`"):
        label_episode(subtask, [False], {})


def test_label_episode_bad_inputs_raise():
    success, infos = _episode("pick", success=[0, 0])
    with pytest.raises(ValueError, match="robot_cumulative_force"):
        label_episode("pick", success, {**infos, "robot_cumulative_force": np.zeros(3)})
    with pytest.raises(ValueError, match="`success`"):
        label_episode("pick", np.zeros((2, 1)), infos)
    with pytest.raises(ValueError, match="empty"):
        label_episode("pick", [], {k: np.zeros(0) for k in infos})
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="`cumulative_force_limit`"):
            label_episode("pick", success, infos, cumulative_force_limit=bad)


def test_all_labels_unique_and_cover_labels():
    assert len(ALL_LABELS) == len(set(ALL_LABELS))
    assert set(ALL_LABELS) == {lab for labs in LABELS.values() for lab in labs}
    assert ALL_LABELS[0] == "straightforward_success"  # codes are stable


def test_label_code_roundtrip():
    for code, label in enumerate(ALL_LABELS):
        assert label_code(label) == code
        assert code_label(code) == label
    assert label_code(None) == -1
    assert label_code(UNKNOWN_LABEL) == -1
    assert code_label(-1) == UNKNOWN_LABEL
    assert code_label(np.int64(3)) == ALL_LABELS[3]


def test_label_code_bad_values_raise():
    with pytest.raises(ValueError, match="`label`"):
        label_code("not_a_label")
    with pytest.raises(ValueError, match="`code`"):
        code_label(len(ALL_LABELS))
    with pytest.raises(ValueError, match="`code`"):
        code_label(-2)


@pytest.mark.parametrize(("subtask", "label", "events", "kwargs"), CASES)
def test_is_success_label_matches_success_branch(subtask, label, events, kwargs):
    assert is_success_label(label) == bool(np.any(kwargs["success"]))


def test_is_success_label_unknown():
    assert not is_success_label(UNKNOWN_LABEL)
    assert set(ALL_LABELS) >= SUCCESS_LABELS
    with pytest.raises(ValueError, match="`label`"):
        is_success_label("nope")


def test_episode_event_recorder_matches_label_episode():
    success, infos = _episode("place", success=[0, 0, 0, 1], grasp=[1, 1, 0, 0], goal=[0, 1, 1, 1])
    recorder = EpisodeEventRecorder()
    for t in range(len(success)):
        recorder.append(bool(success[t]), **{k: v[t] for k, v in infos.items()})
    assert len(recorder) == 4
    assert recorder.label("place") == label_episode("place", success, infos)
    assert recorder.label("place", cumulative_force_limit=1e9)[0] == "placed_in_goal_success"


def test_episode_event_recorder_rejects_changing_signals():
    recorder = EpisodeEventRecorder()
    recorder.append(False, is_grasped=True)
    with pytest.raises(ValueError, match="signals"):
        recorder.append(False, obj_at_goal=True)


def test_episode_event_recorder_reset():
    recorder = EpisodeEventRecorder()
    recorder.append(False, is_grasped=True)
    recorder.reset()
    assert len(recorder) == 0
    recorder.append(False, obj_at_goal=True)  # new names are fine after a reset
    assert len(recorder) == 1


def test_exceeded_force_limit_name():
    assert LIMIT == EXCEEDED_FORCE_LIMIT
