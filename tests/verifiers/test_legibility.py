"""Tests for eve_gym.ops.legibility (framing, separations, occlusion) and the framed verifier view on real envs."""

from __future__ import annotations

import numpy as np
import pytest

from eve_gym.ops.camera import project_points
from eve_gym.ops.legibility import (
    choose_framing,
    crop_intrinsic,
    fit_focal,
    legibility,
    look_at_extrinsic,
    summarize_legibility,
    visible_fraction,
)

K0 = np.array([[256.0, 0, 256], [0, 256.0, 256], [0, 0, 1]])
EYE = np.array([0.3, 0.0, 0.6])
E0 = look_at_extrinsic(EYE, np.array([-0.1, 0.0, 0.1]))  # PickCube's base_camera


def test_look_at_extrinsic_axes_and_centre() -> None:
    target = np.array([0.05, 0.1, 0.02])
    e = look_at_extrinsic(EYE, target)
    np.testing.assert_allclose(e[:, :3] @ e[:, :3].T, np.eye(3), atol=1e-12)
    cam = e @ np.r_[target, 1.0]
    assert abs(cam[0]) < 1e-12 and abs(cam[1]) < 1e-12 and cam[2] > 0  # the target is on the optical axis
    assert (e @ np.r_[target + [0, 0, 0.1], 1.0])[1] < 0  # world up is image up (-v)
    with pytest.raises(ValueError, match="`target`"):
        look_at_extrinsic(EYE, EYE)


def test_fit_focal_fills_the_frame_less_the_margin() -> None:
    pts = np.array([[0.0, 0.05, 0.02], [0.05, -0.05, 0.1], [-0.04, 0.0, 0.05]])
    e = look_at_extrinsic(EYE, pts.mean(0))
    f = fit_focal(pts, e, size=512, margin=0.1)
    k = np.array([[f, 0, 256], [0, f, 256], [0, 0, 1]])
    off = np.abs(project_points(pts, k, e) - 256).max()
    assert off == pytest.approx(0.8 * 256)


def test_crop_intrinsic_centres_and_fits_the_focus_keeping_the_pose() -> None:
    focus = np.array([[0.0, 0.05, 0.02], [0.05, -0.05, 0.1], [-0.04, 0.0, 0.05]])
    k, zoom = crop_intrinsic(focus, E0, K0, size=512, margin=0.1)
    px = project_points(focus, k, E0)
    lo, hi = px.min(0), px.max(0)
    np.testing.assert_allclose((lo + hi) / 2, [256, 256], atol=1e-9)  # centred
    assert (hi - lo).max() == pytest.approx(0.8 * 512)  # fills the frame less the margin
    assert zoom == pytest.approx(k[0, 0] / 256.0) and zoom > 1
    # never wider than the sensor, never more than max_zoom
    far = np.array([[-1.0, -1.0, 0.0], [1.0, 1.0, 0.0]])
    assert crop_intrinsic(far, E0, K0, size=512)[1] == 1.0
    near = np.array([[0.0, 0.0, 0.0], [1e-4, 0.0, 0.0]])
    assert crop_intrinsic(near, E0, K0, size=512, max_zoom=5.0)[1] == 5.0


def test_legibility_separations_lengths_and_named() -> None:
    a = np.array([[100.0, 100.0], [130.0, 100.0], [160.0, 100.0]])
    b = np.array([[100.0, 100.0], [100.0, 140.0], [100.0, 180.0]])
    c = np.array([[100.0, 100.0], [130.0, 105.0], [165.0, 100.0]])  # ends 5 px from a's
    leg = legibility([a, b, c], size=(512, 512), named_px={"cube": np.array([10.0, 10.0]),
                                                           "goal": np.array([600.0, 10.0])})
    assert leg["path_length_px"][:2] == [60.0, 80.0] and leg["min_path_length_px"] == 60.0
    assert leg["min_end_separation_px"] == 5.0 and leg["separation_ok"] is False
    assert leg["min_path_separation_px"] == pytest.approx(np.hypot(0, 5))  # a-c: largest time-aligned gap 5 px
    assert leg["named_in_frame"] == {"cube": True, "goal": False} and leg["all_named_in_frame"] is False
    assert leg["in_frame"] == [1.0, 1.0, 1.0]
    # scaled to the frame: 20 px on 512 px is 10 px on 256 px
    small = legibility([a / 2, b / 2], size=(256, 256))
    assert small["separation_goal_px"] == 10.0 and small["separation_ok"] is True
    assert legibility([a], size=(512, 512))["min_end_separation_px"] is None


def test_visible_fraction_depth_test_and_frame() -> None:
    path = np.array([[10.0, 10.0], [20.0, 10.0], [30.0, 10.0], [600.0, 10.0]])
    depth_img = np.full((64, 64), np.inf, np.float32)
    depth_img[:, 25:] = 0.5  # a wall at 0.5 m over the right part
    point_depth = np.array([1.0, 1.0, 1.0, 1.0])
    inside, visible = visible_fraction(path, (64, 64), point_depth=point_depth, depth_image=depth_img)
    assert inside == 0.75 and visible == 0.5  # the third point is behind the wall, the fourth outside
    # within the tolerance (the gripper around its own TCP) a point still counts as visible
    assert visible_fraction(path[:3], (64, 64), point_depth=np.full(3, 0.51), depth_image=depth_img)[1] == 1.0
    assert visible_fraction(path, (64, 64)) == (0.75, 0.75)


def test_summarize_legibility_means_minima_and_fractions() -> None:
    rows = [{"min_end_separation_px": 10.0, "separation_ok": False, "all_named_in_frame": True},
            {"min_end_separation_px": 30.0, "separation_ok": True, "all_named_in_frame": False},
            {"min_end_separation_px": 50.0, "separation_ok": True, "all_named_in_frame": True}, None]
    s = summarize_legibility(rows)
    assert s["calls"] == 3 and s["mean_min_end_separation_px"] == 30.0 and s["min_min_end_separation_px"] == 10.0
    assert s["frac_separation_ok"] == pytest.approx(0.6667) and s["frac_all_named_in_frame"] == pytest.approx(0.6667)


def test_choose_framing_takes_the_widest_framing_that_keeps_paths_apart() -> None:
    tcp = np.array([0.0, 0.0, 0.1])
    paths = np.stack([np.linspace(tcp, tcp + d, 5) for d in ([0.02, 0, 0], [0, 0.02, 0], [0, -0.02, 0])])
    near = np.concatenate([tcp[None], paths.reshape(-1, 3)])
    wide = np.concatenate([near, [[0.3, 0.3, 0.0], [-0.3, -0.3, 0.0]]])
    name, _, sep = choose_framing(E0, K0, paths, [("scene", wide), ("paths", near)], size=512)
    assert name == "paths" and sep >= 20  # 2 cm apart is too small in the wide view
    spread = paths * 1.0
    spread[:, :, :2] *= 1.0
    far_apart = np.stack([np.linspace(tcp, tcp + d, 5) for d in ([0.2, 0, 0], [0, 0.2, 0], [0, -0.2, 0])])
    name, _, sep = choose_framing(E0, K0, far_apart, [("scene", wide), ("paths", near)], size=512)
    assert name == "scene" and sep >= 20
    with pytest.raises(ValueError, match="`levels`"):
        choose_framing(E0, K0, paths, [], size=512)


# ---------------------------------------------------------------------- real envs
@pytest.fixture(scope="module")
def pick_env():
    import torch

    from eve_gym.tasks.adapters import make_task_env

    torch.set_num_threads(1)
    task, env = make_task_env("PickCube-v1", "pd_ee_delta_pos", sensor_size=256)
    env.reset(seed=3)
    yield task, env.unwrapped
    env.close()


@pytest.mark.sim
def test_framed_view_is_registered_to_the_simulator_gripper(pick_env) -> None:
    """The projected TCP (the simulator's own link pose) lands between the rendered finger pads."""
    from eve_gym.verifiers.inputs import render_view

    task, u = pick_env
    tcp = u.agent.tcp.pose.p[0].numpy().astype(np.float64)
    box = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    focus = tcp[None] + np.array([0.0, 0.025, 0.02]) + 0.05 * box  # off-centre: the TCP is not the image centre
    before = {k: v[0].numpy().copy() for k, v in u.get_sensor_params()["base_camera"].items()}
    view = render_view(u, "base_camera", 0, focus, segmentation=True)
    assert view["zoom"] > 2  # really zoomed
    uv = project_points(tcp[None], view["intrinsic_cv"], view["extrinsic_cv"])[0]
    ids = {link.name: int(link._objs[0].entity.per_scene_id) for link in u.agent.robot.links}
    seg = view["segmentation"]
    fingers = []
    for name in ("panda_leftfinger", "panda_rightfinger"):
        vs, us = np.nonzero(seg == ids[name])
        assert len(us) > 50, f"{name} not rendered in the framed view"
        fingers.append(np.array([us.mean(), vs.mean()]))
    mid, gap = (fingers[0] + fingers[1]) / 2, np.linalg.norm(fingers[0] - fingers[1])
    assert np.linalg.norm(uv - mid) < 0.1 * gap, (uv, mid, gap)
    assert np.linalg.norm(uv - 128) > 20  # not trivially at the centre
    assert min(f[0] for f in fingers) < uv[0] < max(f[0] for f in fingers)  # between the fingers
    # the depth at the finger pads is their camera depth (same camera as the projection)
    v0, u0 = np.round(fingers[0][::-1]).astype(int)
    pad_depth = view["depth"][v0, u0]
    cam_depth = (view["extrinsic_cv"] @ np.r_[tcp, 1.0])[2]
    assert abs(pad_depth - cam_depth) < 0.05
    # the sensor is restored: its parameters and its own render are as before
    after = {k: v[0].numpy() for k, v in u.get_sensor_params()["base_camera"].items()}
    for k in before:
        np.testing.assert_allclose(after[k], before[k], atol=1e-5)
    plain = render_view(u, "base_camera", 0, None)
    np.testing.assert_allclose(plain["intrinsic_cv"], before["intrinsic_cv"], atol=1e-5)
    assert plain["zoom"] == 1.0 and plain["rgb"].shape == (256, 256, 3)


@pytest.mark.sim
@pytest.mark.vlm
@pytest.mark.slow
@pytest.mark.parametrize("task_name", ["PickCube-v1", "StackCube-v1"])
def test_prompts_name_only_what_the_frame_shows(task_name, make_server) -> None:
    """Every object and goal the prompt names is in the frame, or the prompt says it is not (and where)."""
    import torch

    from eve_gym.policies.factory import default_checkpoint, load_policy
    from eve_gym.stack import make_steered
    from eve_gym.tasks.adapters import get_task, make_task_env
    from eve_gym.verifiers.base import verify
    from eve_gym.verifiers.client import VLMClient
    from eve_gym.verifiers.inputs import make_context_fn
    from eve_gym.verifiers.pivot import PivotVerifier
    from eve_gym.verifiers.primitive import PrimitiveVerifier
    from eve_gym.wrappers import nominal_chunk

    torch.set_num_threads(1)
    task, _ = get_task(task_name)
    policy = load_policy(default_checkpoint(task.env_id))
    task, env = make_task_env(task_name, policy.metadata.control_mode, sensor_size=256)
    env = make_steered(env, policy, task=task, num_candidates=8, triggers=("never",), track_events=False, seed=0)
    server = make_server()
    try:
        _, info = env.reset(seed=0)
        for step in range(3):
            inp = make_context_fn(policy, task)(env.unwrapped, 0, info, step=step)
            assert set(inp.landmarks) == {task.object_name, task.goal_name}
            for name in inp.landmarks:
                assert name in task.instruction  # the names are the instruction's own words
            for verifier in (PivotVerifier(VLMClient([server.base_url], "m"), camera=task.camera),
                             PrimitiveVerifier(VLMClient([server.base_url], "m"), camera=task.camera)):
                out = verify(verifier, inp)
                named = out.legibility["named_in_frame"]
                assert set(named) == set(inp.landmarks)
                for name, shown in named.items():
                    outside = f"The {name} is outside this view" in out.prompt
                    assert outside is (not shown), (verifier.name, name, out.legibility)
                marked = "marked with a green ring and a cross" in out.prompt
                hidden_shown = [n for n, m in inp.landmarks.items() if m["drawn"] and named[n]]
                assert marked is bool(hidden_shown)  # a marker is mentioned exactly when one is drawn
                if hidden_shown:  # and it is in the image: green marker pixels where the goal projects
                    key = verifier.view(inp) if hasattr(verifier, "view") else task.camera
                    p = inp.camera_params[key]
                    u, v = np.round(project_points(np.asarray(inp.landmarks[hidden_shown[0]]["pos"])[None],
                                                   p["intrinsic_cv"], p["extrinsic_cv"])[0]).astype(int)
                    r = max(4, round(min(out.image_sent.shape[:2]) / 25))
                    patch = out.image_sent[max(0, v - r - 2): v + r + 3, max(0, u - r - 2): u + r + 3].astype(int)
                    assert ((patch[..., 1] > 200) & (patch[..., 0] < 60)).any()
            _, _, _, _, info = env.step(nominal_chunk(info))
    finally:
        env.close()
