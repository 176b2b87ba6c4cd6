"""Tests for eve_gym.verifiers.pivot: drawing, prompt, PivotVerifier outcomes (selection: tests/ops/test_selection)."""

from __future__ import annotations

import numpy as np
import pytest

from eve_gym.ops.selection import select_diverse
from eve_gym.testing.vlm_server import OUTCOMES, Reply
from eve_gym.verifiers.base import verify
from eve_gym.verifiers.client import VLMClient
from eve_gym.verifiers.pivot import (
    PivotVerifier,
    build_pivot_prompt,
    draw_paths,
    path_colours,
    pivot_schema,
    project_points,
    render_pivot_image,
)

# Four 2-D "chunks" on the unit circle plus a near-duplicate of the first.
CHUNKS = np.array([[[1.0, 0.0]], [[0.0, 1.0]], [[-1.0, 0.0]], [[0.0, -1.0]], [[0.99, 0.1]]], np.float32)


def test_pivot_verifier_draws_spaced_ends(make_input) -> None:
    inp = make_input()
    plain = select_diverse(inp.candidates, 5)
    paths = inp.paths.copy()
    paths[plain[1], -1] = paths[plain[0], -1]  # the second most diverse ends where the first does
    inp = make_input(paths=paths)
    assert PivotVerifier(None, num_paths=5, min_separation_px=None).select(inp).tolist() == plain.tolist()
    spaced = PivotVerifier(None, num_paths=5).select(inp)
    assert int(plain[1]) not in spaced.tolist() and spaced[0] == plain[0] and len(set(spaced.tolist())) == 5
    out = render_pivot_image(inp, spaced, with_legibility=True)[1]
    assert out["separation_ok"] is True
    assert render_pivot_image(inp, plain, with_legibility=True)[1]["min_end_separation_px"] < 1


def test_project_points_known_point() -> None:
    intrinsic = np.array([[200.0, 0, 320], [0, 200.0, 240], [0, 0, 1]])
    # camera at world (0, 0, -2) looking along +z (identity rotation): t = -R @ eye = (0, 0, 2)
    extrinsic = np.hstack([np.eye(3), [[0.0], [0.0], [2.0]]])
    uv = project_points(np.array([[0.5, -0.25, 0.0], [0.0, 0.0, -3.0]]), intrinsic, extrinsic)
    np.testing.assert_allclose(uv[0], [320 + 200 * 0.25, 240 - 200 * 0.125])
    assert np.isnan(uv[1]).all()


def test_path_colours_prefixes_the_palette() -> None:
    assert path_colours(3) == ["blue", "magenta", "yellow"]
    assert path_colours(5) == ["blue", "magenta", "yellow", "cyan", "orange"]
    assert path_colours(7)[5:] == ["red", "green"]  # last: the tabletop cube is red, the goal green
    with pytest.raises(ValueError, match="`n`"):
        path_colours(8)


def test_draw_paths_draws_along_the_path_only() -> None:
    image = np.zeros((64, 64, 3), np.uint8)
    out = draw_paths(
        image,
        [np.array([[10.0, 32.0], [50.0, 32.0]])],
        ["red"],
        end_markers=False,
        start_marker=False,
        thickness=3,
    )
    assert image.sum() == 0  # input untouched
    assert tuple(out[32, 30]) == (230, 25, 25) and out[5:20].sum() == 0


def test_draw_paths_skips_nan_and_marks_ends() -> None:
    image = np.zeros((64, 64, 3), np.uint8)
    path = np.array([[np.nan, np.nan], [10.0, 10.0], [20.0, 20.0]])
    out = draw_paths(
        image, [path, np.full((3, 2), np.nan)], ["blue", "cyan"], orientations=[np.array([1.0, 0.0]), None]
    )
    assert out[20, 20].any() and out[40:, :].sum() == 0
    with pytest.raises(ValueError, match="`colours`"):
        draw_paths(image, [path], ["red", "blue"])


def test_render_pivot_image_differs_where_paths_are_drawn(make_input) -> None:
    inp = make_input()
    idx = select_diverse(inp.candidates, 5)
    drawn = render_pivot_image(inp, idx)
    raw = inp.images["base_camera"]
    assert drawn.shape == raw.shape and drawn.dtype == np.uint8
    changed = np.any(drawn != raw, axis=-1)
    params = inp.camera_params["base_camera"]
    end = project_points(inp.paths[idx[0], -1:], params["intrinsic_cv"], params["extrinsic_cv"])[0]
    u, v = np.round(end).astype(int)
    assert changed[v, u] and 0 < changed.mean() < 0.5
    assert changed[:5, :5].sum() == 0  # far from every path


def test_render_pivot_image_perturbation_is_seeded(make_input) -> None:
    inp = make_input()
    idx = [0, 1, 2]
    a = render_pivot_image(inp, idx, perturb_std=0.01, rng=np.random.default_rng(1))
    b = render_pivot_image(inp, idx, perturb_std=0.01, rng=np.random.default_rng(1))
    assert np.array_equal(a, b) and not np.array_equal(a, render_pivot_image(inp, idx))
    with pytest.raises(ValueError, match="`rng`"):
        render_pivot_image(inp, idx, perturb_std=0.01)


def test_build_pivot_prompt_lists_colours_and_format() -> None:
    prompt = build_pivot_prompt("put the cube in the bowl", ["red", "orange", "blue"])
    assert "put the cube in the bowl" in prompt and "three candidate paths" in prompt
    assert '"blue": follow the blue path' in prompt and '"cyan"' not in prompt
    assert '"reasoning"' in prompt and '"chosen_trajectory"' in prompt and '"none"' in prompt
    assert pivot_schema(["red"])["properties"]["chosen_trajectory"]["enum"] == ["red", "none"]


def test_pivot_verifier_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="`num_paths`"):
        PivotVerifier(None, num_paths=9)
    with pytest.raises(ValueError, match="`traj_perturb`"):
        PivotVerifier(None, traj_perturb=-1.0)


@pytest.mark.parametrize(
    ("overrides", "error"),
    [
        ({"candidates": None}, "no candidates"),
        ({"paths": None}, "no decoded paths"),
        ({"images": {}}, "camera"),
    ],
)
def test_pivot_verifier_abstains_on_missing_inputs(make_input, overrides, error) -> None:
    out = verify(PivotVerifier(None), make_input(**overrides))
    assert out.abstained and out.parse_status == "error" and error in out.error


@pytest.mark.vlm
@pytest.mark.parametrize(("behaviour", "status", "abstained"), OUTCOMES)
def test_pivot_verifier_outcomes(make_server, make_input, behaviour, status, abstained) -> None:
    server = make_server(
        replies=Reply(behaviour, payload={"reasoning": "cyan reaches it", "chosen_trajectory": "Cyan"}),
        hang_s=10.0,
    )
    client = VLMClient([server.base_url], "m", timeout_s=2.0, max_retries=1, backoff_s=0.0)  # < hang_s
    inp = make_input()
    out = verify(PivotVerifier(client, num_paths=5), inp)
    assert out.verifier == "pivot" and out.parse_status == status and out.abstained is abstained
    assert out.latency_s > 0 and out.prompt and out.image_sent is not None
    if abstained:
        assert out.trajectory is None and out.choice == -1 and out.choice_label == "none" and out.error
    else:
        expected = int(select_diverse(inp.candidates, 5)[3])  # cyan is the 4th colour
        assert out.choice == expected and out.choice_label == "cyan" and out.error is None
        assert out.reasoning == "cyan reaches it" and out.raw_reply and out.endpoint == server.base_url
        np.testing.assert_array_equal(out.trajectory, inp.candidates[expected])
        assert out.trajectory.dtype == np.float32 and out.mask is None


@pytest.mark.vlm
def test_pivot_verifier_none_is_a_deliberate_abstention(make_server, make_input) -> None:
    server = make_server(payload={"reasoning": "all collide", "chosen_trajectory": "none"})
    out = verify(PivotVerifier(VLMClient([server.base_url], "m")), make_input())
    assert (
        out.abstained
        and out.parse_status == "abstain"
        and out.error is None
        and out.reasoning == "all collide"
    )


@pytest.mark.vlm
def test_pivot_verifier_sends_annotated_image_and_schema(make_server, make_input) -> None:
    server = make_server()  # payload from the request's schema: the first colour
    inp = make_input(candidates=make_input().candidates[:3], paths=make_input().paths[:3])
    out = verify(PivotVerifier(VLMClient([server.base_url], "m", image_size=112), num_paths=5), inp)
    assert out.choice_label == "blue" and not out.abstained
    body = server.requests[0]["json"]
    enum = body["response_format"]["json_schema"]["schema"]["properties"]["chosen_trajectory"]["enum"]
    assert enum == ["blue", "magenta", "yellow", "none"]  # only 3 candidates: 3 paths
    assert body["messages"][0]["content"][-1]["text"] == out.prompt
    assert not np.array_equal(out.image_sent, inp.images["base_camera"])
