"""Tests for eve_gym.verifiers.primitive: primitive directions, prompts, and PrimitiveVerifier outcomes."""

from __future__ import annotations

import numpy as np
import pytest

from eve_gym.testing.vlm_server import OUTCOMES, Reply
from eve_gym.verifiers.base import verify
from eve_gym.verifiers.client import VLMClient
from eve_gym.verifiers.primitive import (
    PRIMITIVES,
    PrimitiveVerifier,
    build_primitive_prompt,
    camera_horizontal_axes,
    mobile_choice,
    primitive_displacement,
    primitive_schema,
)

# A camera looking back along world -x, tilted 30 degrees down: image right is world +y,
# so "left" is world -y and "forward" (into the scene) is world -x.
_TILT = np.deg2rad(30)
_Z = np.array([-np.cos(_TILT), 0.0, -np.sin(_TILT)])  # viewing direction
_X = np.array([0.0, 1.0, 0.0])  # image right
_Y = np.cross(_Z, _X)  # image down
TILTED = np.hstack([np.stack([_X, _Y, _Z]), np.zeros((3, 1))])
# A camera looking straight down with image-up = world +x and image right = world -y.
TOP_DOWN = np.hstack([np.array([[0.0, -1, 0], [-1, 0, 0], [0, 0, -1]]), np.zeros((3, 1))])


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("Nudge Left", [0, -1, 0]),
        ("Nudge Right", [0, 1, 0]),
        ("Nudge Up", [0, 0, 1]),
        ("Nudge Down", [0, 0, -1]),
        ("Nudge Forward", [-1, 0, 0]),
        ("Retreat", [1, 0, 0]),
    ],
)
def test_primitive_displacement_in_tilted_camera_view(name, expected) -> None:
    disp, grip = primitive_displacement(name, TILTED, 0.05)
    np.testing.assert_allclose(disp, 0.05 * np.array(expected), atol=1e-12)
    assert grip is None


@pytest.mark.parametrize(
    ("name", "expected"), [("nudge left", [0, 1, 0]), ("NUDGE FORWARD", [1, 0, 0]), ("Retreat", [-1, 0, 0])]
)
def test_primitive_displacement_top_down_camera_uses_image_up(name, expected) -> None:
    np.testing.assert_allclose(primitive_displacement(name, TOP_DOWN, 1.0)[0], expected, atol=1e-12)


def test_camera_horizontal_axes_are_unit_and_flat() -> None:
    for extrinsic in (TILTED, TOP_DOWN):
        right, forward = camera_horizontal_axes(extrinsic)
        assert right[2] == forward[2] == 0.0 and abs(right @ forward) < 1e-12
        np.testing.assert_allclose([np.linalg.norm(right), np.linalg.norm(forward)], 1.0)
        np.testing.assert_allclose(np.cross(forward, [0, 0, 1]), right, atol=1e-12)  # right-handed


@pytest.mark.parametrize(("name", "grip"), [("Gripper Open", 1.0), ("gripper close", -1.0)])
def test_primitive_displacement_gripper_commands(name, grip) -> None:
    disp, cmd = primitive_displacement(name, TILTED, 0.05)
    assert cmd == grip and not disp.any()


def test_primitive_displacement_rejects_unknown_names() -> None:
    with pytest.raises(ValueError, match="unknown primitive"):
        primitive_displacement("Spin", TILTED, 0.05)


@pytest.mark.parametrize(
    ("action", "expected"),
    [
        (
            {"move": 1, "rotate": None, "grip": -1},
            (2 * 16 + 3 * 4 + 0, {"move": 1, "rotate": None, "grip": -1}),
        ),
        (
            {"move": "0", "rotate": "null", "grip": 1.0},
            (1 * 16 + 3 * 4 + 2, {"move": 0, "rotate": None, "grip": 1}),
        ),
        ({"move": 2, "rotate": 0, "grip": -1}, None),
        ({"move": 0.5, "rotate": 0, "grip": -1}, None),
        ({"move": 0, "rotate": 0, "grip": 0}, None),
        ("forward", None),
    ],
)
def test_mobile_choice_validates_values(action, expected) -> None:
    assert mobile_choice(action) == expected


def test_build_primitive_prompt_styles() -> None:
    arm = build_primitive_prompt("open the drawer", goal_marked=True, num_history=2)
    assert "open the drawer" in arm and "green ring" in arm and "3 images" in arm
    assert all(f'"{name}"' in arm for name in PRIMITIVES) and '"gripper_state"' in arm
    mobile = build_primitive_prompt("place the can", style="mobile")
    assert '"move"' in mobile and '"rotate"' in mobile and '"grip"' in mobile and "green ring" not in mobile
    assert list(primitive_schema("mobile")["properties"]) == ["reasoning", "action"]
    assert primitive_schema()["properties"]["chosen_trajectory"]["enum"][-1] == "none"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"magnitude_m": 0}, "magnitude_m"),
        ({"noise_std": -1}, "noise_std"),
        ({"history_frames": -1}, "history_frames"),
        ({"style": "legs"}, "style"),
        ({"style": "mobile"}, "base_action_dims"),
    ],
)
def test_primitive_verifier_rejects_bad_arguments(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        PrimitiveVerifier(None, **kwargs)


@pytest.mark.parametrize(
    ("overrides", "error"),
    [
        ({"primitive_mapper": None}, "no primitive mapper"),
        ({"candidates": None}, "chunk size unknown"),
        ({"images": {}}, "camera"),
    ],
)
def test_primitive_verifier_abstains_on_missing_inputs(make_input, overrides, error) -> None:
    out = verify(PrimitiveVerifier(None), make_input(**overrides))
    assert out.abstained and out.parse_status == "error" and error in out.error


@pytest.mark.vlm
@pytest.mark.parametrize(("behaviour", "status", "abstained"), OUTCOMES)
def test_primitive_verifier_outcomes(make_server, make_input, behaviour, status, abstained) -> None:
    payload = {"reasoning": "too far right", "chosen_trajectory": "nudge left", "gripper_state": "open"}
    server = make_server(replies=Reply(behaviour, payload=payload), hang_s=10.0)
    client = VLMClient([server.base_url], "m", timeout_s=2.0, max_retries=1, backoff_s=0.0)  # < hang_s
    inp = make_input()
    out = verify(PrimitiveVerifier(client, magnitude_m=0.04), inp)
    assert out.verifier == "primitive" and out.parse_status == status and out.abstained is abstained
    if abstained:
        assert out.trajectory is None and out.choice == -1 and out.error
        return
    assert out.choice == list(PRIMITIVES).index("Nudge Left") and out.choice_label == "Nudge Left"
    disp, _ = primitive_displacement("Nudge Left", inp.camera_params["base_camera"]["extrinsic_cv"], 0.04)
    expected, mask = inp.primitive_mapper(disp, None, inp.candidates.shape[1])
    np.testing.assert_allclose(out.trajectory, expected)
    np.testing.assert_array_equal(out.mask, mask)
    assert not out.mask[:, -1].any()  # a nudge leaves the gripper to the base policy


@pytest.mark.vlm
def test_primitive_verifier_marks_goal_and_sends_history(make_server, make_input) -> None:
    server = make_server(
        payload={"reasoning": "r", "chosen_trajectory": "Gripper Close", "gripper_state": "open"}
    )
    past = [{"base_camera": np.full((128, 128, 3), v, np.uint8)} for v in (10, 20, 30)]
    inp = make_input(history=past, candidates=None, meta={"chunk_size": 6})
    out = verify(PrimitiveVerifier(VLMClient([server.base_url], "m"), history_frames=2), inp)
    assert out.choice_label == "Gripper Close" and out.trajectory.shape == (6, 4)
    assert out.mask[:, -1].all() and (out.trajectory[:, -1] == -1).all() and not out.trajectory[:, :3].any()
    content = server.requests[0]["json"]["messages"][0]["content"]
    assert [c["type"] for c in content] == ["image_url"] * 3 + ["text"]
    assert "green ring" in out.prompt and "3 images" in out.prompt
    assert not np.array_equal(out.image_sent, inp.images["base_camera"])
    plain = PrimitiveVerifier(VLMClient([server.base_url], "m"), mark_goal=False, draw_directions=False)
    unmarked = verify(plain, make_input())
    assert (
        np.array_equal(unmarked.image_sent, inp.images["base_camera"]) and "green ring" not in unmarked.prompt
    )


@pytest.mark.vlm
def test_primitive_verifier_hold_gripper_and_noise(make_server, make_input) -> None:
    server = make_server(
        payload={"reasoning": "r", "chosen_trajectory": "Nudge Up", "gripper_state": "close"}
    )
    client = VLMClient([server.base_url], "m")
    held = verify(PrimitiveVerifier(client, hold_gripper=True), make_input())
    assert held.mask[:, -1].all() and (held.trajectory[:, -1] == -1).all()
    noisy = [
        verify(PrimitiveVerifier(client, noise_std=0.01, seed=s), make_input()).trajectory for s in (0, 0, 1)
    ]
    assert np.array_equal(noisy[0], noisy[1]) and not np.array_equal(noisy[0], noisy[2])


@pytest.mark.vlm
def test_primitive_verifier_none_abstains(make_server, make_input) -> None:
    server = make_server(
        payload={"reasoning": "fine as is", "chosen_trajectory": "None", "gripper_state": "open"}
    )
    out = verify(PrimitiveVerifier(VLMClient([server.base_url], "m")), make_input())
    assert out.abstained and out.parse_status == "abstain" and out.error is None


@pytest.mark.vlm
@pytest.mark.parametrize(
    ("action", "dims", "values", "abstained"),
    [
        ({"move": 1, "rotate": None, "grip": -1}, [0, 3], [1.0, -1.0], False),
        ({"move": None, "rotate": -1, "grip": None}, [1], [-2.0], False),
        ({"move": None, "rotate": None, "grip": None}, [], [], True),
    ],
)
def test_primitive_verifier_mobile_style(make_server, make_input, action, dims, values, abstained) -> None:
    server = make_server(payload={"reasoning": "r", "action": action})
    inp = make_input(
        action_low=np.array([-1.0, -2.0, -1.0, -1.0]), action_high=np.array([1.0, 2.0, 1.0, 1.0])
    )
    out = verify(
        PrimitiveVerifier(VLMClient([server.base_url], "m"), style="mobile", base_action_dims=(0, 1)), inp
    )
    assert out.abstained is abstained
    if abstained:
        assert out.parse_status == "abstain"
        return
    assert np.flatnonzero(out.mask[0]).tolist() == dims and out.mask.all(axis=0).sum() == len(dims)
    np.testing.assert_allclose(out.trajectory[:, dims], np.tile(values, (4, 1)))
    assert out.choice == mobile_choice(action)[0] and "move=" in out.choice_label
    assert server.requests[0]["json"]["response_format"]["json_schema"]["schema"]["properties"]["action"]
