"""Visual variants of the SimplerEnv-style tasks change what the cameras see and nothing else."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eve_gym.envs import make_env
from eve_gym.tasks.adapters import get_task, make_task_env
from eve_gym.tasks.simpler_expert import expert_action
from eve_gym.tasks.simpler_scene import POLICY_CAMERA
from eve_gym.tasks.simpler_variants import VISUAL_KINDS

pytestmark = pytest.mark.sim

VARIANTS = {"light": 1.0, "tabletex": 1.0, "bg": 1.0, "distract": 4, "pcam": 0.03}
STEPS = 6


def _rollout(env, seed: int):
    """Images, flat states and infos of a short expert rollout from reset(seed)."""
    obs, info = env.reset(seed=seed)
    u = env.unwrapped
    imgs, states, infos = [obs["sensor_data"][POLICY_CAMERA]["rgb"][0].numpy()], [obs["state"][0].numpy()], [info]
    for _ in range(STEPS):
        tcp, obj = u.agent.tcp.pose.p[0].numpy(), u.source.pose.p[0].numpy()
        a, _ = expert_action(tcp, obj, u._place_point()[0].numpy(), bool(u.agent.is_grasping(u.source)[0]),
                             u.source_half, u.clearance)
        obs, _, _, _, info = env.step(torch.as_tensor(a)[None])
        imgs.append(obs["sensor_data"][POLICY_CAMERA]["rgb"][0].numpy())
        states.append(obs["state"][0].numpy())
        infos.append(info)
    return np.stack(imgs).astype(np.int16), np.stack(states), infos


def _env(**variants):
    return make_env("PutCubeOnPlate-v1", obs_mode="state+rgb", control_mode="pd_ee_delta_pos",
                    max_episode_steps=160, visual_variants=variants)


@pytest.fixture(scope="module")
def nominal():
    env = _env()
    try:
        yield _rollout(env, 3)
    finally:
        env.close()


def test_the_variant_table_covers_every_kind():
    assert set(VARIANTS) == set(VISUAL_KINDS)


@pytest.mark.parametrize("kind", sorted(VARIANTS))
def test_each_variant_changes_the_pixels_and_not_the_state_or_the_scores_and_repeats_by_seed(kind, nominal):
    imgs0, states0, infos0 = nominal
    env = _env(**{kind: VARIANTS[kind]})
    try:
        imgs, states, infos = _rollout(env, 3)
        env.reset(seed=4)  # another episode between the two
        again, _, _ = _rollout(env, 3)
    finally:
        env.close()
    changed = np.abs(imgs[0] - imgs0[0]).max(-1) > 24  # the policy sees the variant at the first observation
    assert changed.mean() >= 0.01  # >= 1 % of the pixels (4 distractors cover about 2 %, the others 20-60 %)
    np.testing.assert_array_equal(states, states0)  # physics and state observations unchanged, bit for bit
    for key in ("success", "src_on_target", "is_grasped", "moved_correct_obj"):
        assert [bool(i[key][0]) for i in infos] == [bool(i[key][0]) for i in infos0], key
    np.testing.assert_array_equal(again, imgs)  # same variant, same seed: the same pixels


def test_the_variant_is_drawn_per_episode_seed():
    env = _env(light=1.0, tabletex=1.0)
    try:
        u = env.unwrapped
        env.reset(seed=5)
        lights5 = [tuple(c.color) for e in u.scene.sub_scenes[0].entities for c in e.components
                   if hasattr(c, "shadow_half_size")]
        env.reset(seed=6)
        lights6 = [tuple(c.color) for e in u.scene.sub_scenes[0].entities for c in e.components
                   if hasattr(c, "shadow_half_size")]
    finally:
        env.close()
    assert lights5 and lights5 != lights6


def test_shift_tokens_reach_the_env_and_bad_values_are_refused_with_the_field_named():
    task, shift = get_task("PutCubeOnPlate-v1@light0.5+tabletex0.3+bg1+distract2+pcam0.02")
    assert shift == {"visual_light": 0.5, "visual_tabletex": 0.3, "visual_bg": 1.0, "visual_distract": 2.0,
                     "visual_pcam": 0.02}
    _, env = make_task_env("PutCubeOnPlate-v1@distract2+pcam0.02", "pd_ee_delta_pos")
    try:
        assert env.unwrapped.visual_variants == {"distract": 2.0, "pcam": 0.02}
    finally:
        env.close()
    for bad, field in (("distract5", "distract"), ("tabletex1.5", "tabletex"), ("bg2", "bg")):
        with pytest.raises(ValueError, match=rf"visual_variants\[.{field}.\]"):
            make_task_env(f"PutCubeOnPlate-v1@{bad}", "pd_ee_delta_pos")
    # not a SimplerEnv-style task: refused with the token, the env and the kwarg named (was gym.make's TypeError)
    with pytest.raises(ValueError, match=r"shift 'light1' does not apply to PickCube-v1 .*visual_variants"):
        make_task_env("PickCube-v1@light1", "pd_ee_delta_pos")


def test_the_verifier_camera_sees_the_policy_cameras_frame_under_the_variants():
    """Pivot draws on ``base_camera`` (rendered by the verifier input's ``render_view``): under a moved policy camera
    and changed light it shares the policy camera's pose and field of view, and its image, shrunk to 64 x 64, is the
    policy's image up to resampling (far closer to it than the nominal scene's image is)."""
    import cv2

    from eve_gym.tasks.simpler_scene import VERIFIER_CAMERA
    from eve_gym.verifiers.inputs import render_view

    def frames(**variants):
        env = _env(**variants)
        try:
            obs, _ = env.reset(seed=5)
            u = env.unwrapped
            pol, ver = u._sensors[POLICY_CAMERA].get_params(), u._sensors[VERIFIER_CAMERA].get_params()
            images = {POLICY_CAMERA: obs["sensor_data"][POLICY_CAMERA]["rgb"][0].numpy(),
                      VERIFIER_CAMERA: render_view(u, VERIFIER_CAMERA)["rgb"]}
            return pol, ver, images
        finally:
            env.close()

    pol, ver, img = frames(pcam=0.03, light=1.0)
    assert torch.allclose(pol["extrinsic_cv"], ver["extrinsic_cv"], atol=1e-6)
    p, v = pol["intrinsic_cv"][0], ver["intrinsic_cv"][0]
    scale = img[VERIFIER_CAMERA].shape[1] / img[POLICY_CAMERA].shape[1]
    assert torch.allclose(v[:2, :2], p[:2, :2] * scale, rtol=1e-4)  # the same field of view
    small = cv2.resize(img[VERIFIER_CAMERA], img[POLICY_CAMERA].shape[:2][::-1], interpolation=cv2.INTER_AREA)
    same = np.abs(small.astype(np.int16) - img[POLICY_CAMERA]).mean()
    _, _, nominal = frames()
    other = np.abs(nominal[POLICY_CAMERA].astype(np.int16) - img[POLICY_CAMERA]).mean()
    assert same < 0.25 * other, (same, other)
