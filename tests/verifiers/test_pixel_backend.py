"""Tests for the image-only `pixel` verifier server (eve_gym.verifiers.pixel_backend), over real loopback HTTP."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from eve_gym.verifiers.audit import AuditLog
from eve_gym.verifiers.base import VerifierInput, verify
from eve_gym.verifiers.client import VLMClient, encode_image
from eve_gym.verifiers.pivot import PALETTE, PivotVerifier, draw_paths, marker_radius, path_colours, pivot_schema
from eve_gym.verifiers.pixel_backend import (
    PixelPolicy,
    PixelVerifierServer,
    blob_centre,
    colour_mask,
    decode_request,
    find_disc,
)
from eve_gym.verifiers.primitive import PrimitiveVerifier, primitive_schema

SIZE = 256
TASK = "The task is: pick up the red cube and move it to the green goal point"


def _scene(cube_uv=(190, 60), goal_uv=(40, 200)) -> np.ndarray:
    img = np.full((SIZE, SIZE, 3), (150, 100, 60), np.uint8)  # a wooden table
    u, v = cube_uv
    img[v - 15 : v + 15, u - 15 : u + 15] = (200, 20, 20)  # the red cube
    cv2.circle(img, goal_uv, 10, (0, 255, 0), 2)  # the drawn goal marker
    return img


def _request(image: np.ndarray, prompt: str, schema: dict | None) -> dict:
    body = {"model": "eve-pixel", "messages": [{"role": "user", "content": [
        {"type": "image_url", "image_url": {"url": encode_image(image)}}, {"type": "text", "text": prompt}]}]}
    if schema is not None:
        body["response_format"] = {"type": "json_schema", "json_schema": {"name": "x", "schema": schema}}
    return body


def _fan(start, ends) -> list[np.ndarray]:
    return [np.linspace(start, e, 6) for e in ends]


def test_segmentation_helpers_find_discs_objects_and_ignore_lines() -> None:
    img = _scene()
    paths = _fan((128, 128), [(180, 70), (60, 190), (200, 200)])
    drawn = draw_paths(img, paths, path_colours(3))
    r = marker_radius(SIZE)
    for colour, end in zip(path_colours(3), [(180, 70), (60, 190), (200, 200)]):
        np.testing.assert_allclose(find_disc(drawn, PALETTE[colour], r), end, atol=1.5)
    line_only = draw_paths(img, paths, path_colours(3), end_markers=False)
    assert find_disc(line_only, PALETTE["blue"], r) is None  # a line alone is not a disc
    np.testing.assert_allclose(blob_centre(colour_mask(img, "red")), (189.5, 59.5), atol=0.6)
    with pytest.raises(ValueError, match="`colour`"):
        colour_mask(img, "ultraviolet")


def test_decode_request_reads_images_text_and_schema() -> None:
    img = _scene()
    images, text, schema = decode_request(_request(img, "hello", {"type": "object"}))
    assert len(images) == 1 and np.array_equal(images[0], img) and text == "hello" and schema == {"type": "object"}


@pytest.mark.parametrize("with_schema", [True, False])
def test_pivot_answer_is_the_path_ending_nearest_the_target(with_schema) -> None:
    colours = path_colours(3)
    ends = [(60, 190), (186, 64), (200, 210)]  # the magenta path ends on the cube
    image = draw_paths(_scene(), _fan((128, 128), ends), colours)
    prompt = TASK + "\n" + "\n".join(f'- "{c}": follow the {c} path.' for c in colours)
    reply = json.loads(PixelPolicy().answer(_request(image, prompt, pivot_schema(colours) if with_schema else None)))
    assert reply["chosen_trajectory"] == "magenta"
    # once the gripper (the start dot) is on the cube, the target is the goal marker
    image = draw_paths(_scene(cube_uv=(128, 128)), _fan((128, 128), ends), colours)
    reply = json.loads(PixelPolicy().answer(_request(image, prompt, pivot_schema(colours))))
    assert reply["chosen_trajectory"] == "blue" and "goal" in reply["reasoning"]


PUSH = "The task is: push the blue cube into the red and white target region"


def _push_scene(cube_uv=(150, 80)) -> np.ndarray:
    """A wooden table, a shaded blue cube and a red and white target below it (PushCube-v1 from above)."""
    img = np.full((SIZE, SIZE, 3), (200, 120, 75), np.uint8)
    for r, colour in ((60, (205, 70, 75)), (45, (230, 230, 230)), (30, (205, 70, 75)), (15, (230, 230, 230))):
        cv2.circle(img, (150, 220), r, colour, -1)
    u, v = cube_uv
    img[v - 14 : v + 14, u - 14 : u + 14] = (40, 70, 170)
    return img


def test_push_prompts_target_the_contact_point_behind_the_object_then_the_goal() -> None:
    """Push and pull: reach the cube's far side from the goal first (the cube is not grasped), then drive it
    to the target; the blue drawn paths are not taken for the blue cube."""
    colours = path_colours(3)
    # the target is below the cube (image +v), so the contact point is above it: about (148, 55)
    ends = [(150, 56), (190, 80), (110, 130)]
    image = draw_paths(_push_scene(), _fan((200, 40), ends), colours)
    reply = json.loads(PixelPolicy().answer(_request(image, PUSH, pivot_schema(colours))))
    assert reply["chosen_trajectory"] == "blue" and "contact point" in reply["reasoning"], reply
    # with the gripper dot behind the cube on the push line, the target is the goal: the path toward it wins
    ends = [(150, 30), (220, 60), (140, 180)]
    image = draw_paths(_push_scene(), _fan((150, 58), ends), colours)
    reply = json.loads(PixelPolicy().answer(_request(image, PUSH, pivot_schema(colours))))
    assert reply["chosen_trajectory"] == "yellow" and "goal" in reply["reasoning"], reply


def test_pivot_answer_none_when_nothing_is_drawn() -> None:
    reply = json.loads(PixelPolicy().answer(_request(_scene(), TASK, pivot_schema(path_colours(3)))))
    assert reply["chosen_trajectory"] == "none"


def test_mobile_prompts_get_all_null_commands() -> None:
    reply = json.loads(PixelPolicy().answer(_request(_scene(), TASK, primitive_schema("mobile"))))
    assert reply["action"] == {"move": None, "rotate": None, "grip": None}


def _input(make_input, **kw) -> VerifierInput:
    """The conftest scene with a red cube drawn into the image where the world point (0, 0.2, 0.25) projects."""
    inp = make_input(instruction="pick up the red cube and move it to the green goal point", **kw)
    params = inp.camera_params["base_camera"]
    from eve_gym.ops.camera import project_points

    image = inp.images["base_camera"].copy()
    u, v = np.round(project_points(np.array([[0.0, 0.2, 0.25]]), params["intrinsic_cv"], params["extrinsic_cv"])[0])
    image[int(v) - 8 : int(v) + 8, int(u) - 8 : int(u) + 8] = (200, 20, 20)
    inp.images = {"base_camera": image}
    inp.landmarks = {"red cube": {"pos": np.array([0.0, 0.2, 0.25]), "radius": 0.02, "kind": "object", "drawn": False}}
    return inp


@pytest.mark.vlm
def test_pixel_server_through_the_vlm_path_with_audit(make_input, tmp_path) -> None:
    """PivotVerifier -> VLMClient -> HTTP -> pixel server -> parse -> audit, as for a real VLM."""
    inp = _input(make_input)
    with PixelVerifierServer() as server:
        client = VLMClient([server.base_url], "eve-pixel", image_size=224)
        out = verify(PivotVerifier(client, num_paths=5), inp)
    assert not out.abstained and out.parse_status == "ok" and out.endpoint == server.base_url
    assert out.reasoning.startswith("pixel: target above the object")  # the gripper is not over the cube yet
    # the chosen path is the drawn candidate whose end is nearest that target, in the image as sent
    import re

    target = np.array([float(v) for v in re.search(r"at \[([-0-9.]+), ([-0-9.]+)\]", out.reasoning).groups()])
    ends = np.asarray(out.legibility["end_px"]) * 224 / 128  # the client resized 128 px to 224 px
    idx = PivotVerifier(None, num_paths=5).select(inp)
    assert out.choice == int(idx[np.argmin(np.linalg.norm(ends - target, axis=1))])
    cube_px = blob_centre(colour_mask(inp.images["base_camera"], "red")) * 224 / 128
    assert target[1] < cube_px[1] and abs(target[0] - cube_px[0]) < 3  # straight above the cube in the image
    assert out.legibility["num_paths"] == 5 and out.legibility["named_in_frame"] == {"red cube": True}
    rec = AuditLog(tmp_path).record(out, inp.meta)
    assert rec["legibility"]["min_end_separation_px"] == out.legibility["min_end_separation_px"]
    assert len(server.requests) == 1 and "json" not in server.requests[0]  # no images kept in memory


@pytest.mark.vlm
def test_pixel_server_answers_primitive_prompts(make_input) -> None:
    inp = _input(make_input)
    with PixelVerifierServer() as server:
        client = VLMClient([server.base_url], "eve-pixel", image_size=224)
        out = verify(PrimitiveVerifier(client, magnitude_m=0.15), inp)  # 5 cm is 6 px in this small scene
    assert out.parse_status == "ok" and not out.abstained, out.raw_reply
    # the cube is 20 cm toward world +y of the gripper, which this camera (at +x, looking along -x) sees
    # as image right; Nudge Right is the primitive that moves the gripper toward +y
    assert out.choice_label == "Nudge Right", out.reasoning
    from eve_gym.verifiers.primitive import primitive_displacement

    assert primitive_displacement("Nudge Right", inp.camera_params["base_camera"]["extrinsic_cv"], 0.05)[0][1] > 0
    assert out.legibility["num_paths"] == 6  # six drawn directions, measured like paths


def test_gripper_dot_is_found_after_the_client_resizes() -> None:
    """The start dot's white rim blurs when the client resizes 512 px to 448 px; it must still be found."""
    from eve_gym.verifiers.client import resize_for_vlm
    from eve_gym.verifiers.pixel_backend import find_start

    img = np.full((512, 512, 3), (150, 100, 60), np.uint8)
    drawn = draw_paths(img, _fan((300, 250), [(100, 100), (420, 120), (250, 450)]), path_colours(3))
    small = resize_for_vlm(drawn, 448)
    found = find_start(small, marker_radius(448))
    assert found is not None
    np.testing.assert_allclose(found, np.array([300, 250]) * 448 / 512, atol=1.5)


@pytest.mark.sim
@pytest.mark.vlm
@pytest.mark.slow
def test_eve_eval_with_the_pixel_backend_runs_a_real_env_through_the_vlm_path(tmp_path) -> None:
    """`--verifiers pixel`: eve-eval starts the server, asks it through VLMClient; legibility in audit, summary."""
    import dataclasses

    from eve_gym.eval.config import EvalConfig, VerifierBackendConfig
    from eve_gym.eval.evaluate import run_eval
    from eve_gym.eval.presets import ARMS

    arm = dataclasses.replace(ARMS["always"], name="always")
    cfg = EvalConfig(tasks=("PickCube-v1@qpos0.1",), arms=(arm,), episodes=1, num_candidates=8, workers=1,
                     audit=True, out=str(tmp_path), verifier=VerifierBackendConfig(backend="pixel"))
    summary = run_eval(cfg, argv=["test"], progress=False)
    log = tmp_path / "verifier_calls" / "PickCube-v1_qpos0.1__always" / "verifier_calls.jsonl"
    calls = [json.loads(line) for line in log.read_text().splitlines()]
    assert calls and {c["verifier"] for c in calls} == {"pivot", "primitive"}
    assert all(c["endpoint"].startswith("http://127.0.0.1:") for c in calls)
    assert all(c["parse_status"] in ("ok", "abstain") and c["raw_reply"] for c in calls)
    assert all(c["reasoning"].startswith("pixel:") and c["legibility"]["view"]["framed"] for c in calls)
    leg = summary["legibility"]["PickCube-v1@qpos0.1"]["always"]
    assert leg["pivot"]["calls"] == sum(c["verifier"] == "pivot" for c in calls) > 0
    assert 0.0 <= leg["pivot"]["frac_separation_ok"] <= 1.0
