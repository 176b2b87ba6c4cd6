"""SimplerEnv-style tasks (eve_gym.tasks.simpler_*) on real ManiSkill3 CPU envs: scoring, expert, eval path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eve_gym.envs import make_env, state_layout
from eve_gym.tasks.simpler_expert import expert_action, run_expert_episode
from eve_gym.tasks.simpler_scene import POLICY_CAMERA, SIMPLER_IDS, VERIFIER_CAMERA
from eve_gym.training.demos import generate_simpler_demos

pytestmark = pytest.mark.sim

PICKCUBE_LAYOUT = ["agent/qpos", "agent/qvel", "extra/is_grasped", "extra/tcp_pose", "extra/goal_pos",
                   "extra/obj_pose", "extra/tcp_to_obj_pos", "extra/obj_to_goal_pos"]


def _env(env_id: str, **kw):
    return make_env(env_id, control_mode="pd_ee_delta_pos", max_episode_steps=160, **kw)


@pytest.mark.parametrize("env_id", SIMPLER_IDS)
def test_expert_succeeds_and_info_records_simpler_scores_and_the_instruction(env_id):
    env = _env(env_id)
    try:
        obs, info = env.reset(seed=0)
        assert tuple(obs.shape) == (1, 42)
        assert list(state_layout(env)) == PICKCUBE_LAYOUT  # PickCube's 42-D state, place point as goal_pos
        u = env.unwrapped
        assert info["instruction"] == [u.instruction] == u.get_language_instruction()
        for key in ("success", "src_on_target", "is_src_obj_grasped", "consecutive_grasp", "ever_grasped",
                    "ever_consecutive_grasp", "moved_correct_obj"):
            assert not bool(info[key][0]), key  # nothing is grasped, moved or placed at the start
        res = run_expert_episode(env, 0, 160)
        assert res["success_once"] and res["ever_grasped"], res
        assert res["steps"] < 160  # terminated on success, not at the horizon
    finally:
        env.close()


def test_success_needs_the_cube_released_on_the_plate_not_beside_it_or_held():
    from mani_skill.utils.structs.pose import Pose

    env = _env("PutCubeOnPlate-v1")
    try:
        env.reset(seed=1)
        u = env.unwrapped
        plate = u.target.pose.p[0].clone()

        def put(dx: float, dz: float) -> dict:
            p = plate.clone()
            p[0] += dx
            p[2] = u.target_top + u.source_half + u.plate_half + dz
            u.source.set_pose(Pose.create_from_pq(p[None]))
            for _ in range(3):
                *_, info = env.step(torch.tensor([[0.0, 0.0, 0.0, 1.0]]))
            return {k: bool(info[k][0]) for k in ("success", "src_on_target", "moved_correct_obj")}

        held = []  # the expert carries the cube over the plate: on target (SimplerEnv) while still held
        for _ in range(40):
            tcp, obj = u.agent.tcp.pose.p[0].numpy(), u.source.pose.p[0].numpy()
            a, _ = expert_action(tcp, obj, u._place_point()[0].numpy(), bool(u.agent.is_grasping(u.source)[0]),
                                 u.source_half, u.clearance)
            *_, term, _, info = env.step(torch.as_tensor(a)[None])
            held.append((bool(info["src_on_target"][0]), bool(info["is_grasped"][0]), bool(info["success"][0])))
            if bool(term[0]):
                break
        assert (True, True, False) in held and held[-1] == (True, False, True)
        env.reset(seed=1)
        assert put(0.0, 0.0) == {"success": True, "src_on_target": True, "moved_correct_obj": True}
        beside = put(u.plate_radius + 0.05, -u.plate_half * 2)  # on the table next to the plate
        assert not beside["success"] and not beside["src_on_target"]
    finally:
        env.close()


def test_sensor_size_sets_the_verifier_camera_only_and_rgb_obs_carry_no_privileged_state():
    env = _env("PutCubeOnPlate-v1", obs_mode="rgb", sensor_size=96)
    try:
        obs, _ = env.reset(seed=0)
        assert set(obs["sensor_data"]) == {POLICY_CAMERA}
        assert tuple(obs["sensor_data"][POLICY_CAMERA]["rgb"].shape) == (1, 64, 64, 3)
        assert set(obs["extra"]) == {"tcp_pose"} and set(obs["agent"]) == {"qpos", "qvel"}
        cams = env.unwrapped._sensors
        assert (cams[VERIFIER_CAMERA].camera.get_width(), cams[POLICY_CAMERA].camera.get_width()) == (96, 64)
    finally:
        env.close()


@pytest.mark.slow
def test_demos_record_the_policy_camera_and_the_state_file_loads_for_training(tmp_path):
    import h5py

    from eve_gym.training.dataset import load_demos
    from eve_gym.training.demos import demo_files, generate_demos

    rgb = generate_demos("PutCubeOnPlate-v1", 1, ["pd_ee_delta_pos"], tmp_path, obs_mode="rgb")[0]
    with h5py.File(rgb, "r") as h5:
        assert len(h5.keys()) == 1
        g = h5["traj_0"]
        img, act = g["obs/sensor_data/policy_camera/rgb"], g["actions"]
        assert img.dtype == np.uint8 and img.shape[1:] == (64, 64, 3) and img.shape[0] == act.shape[0] + 1
        assert act.shape[1] == 4 and bool(np.asarray(g["success"])[-1])
    state = generate_simpler_demos("PutCubeOnPlate-v1", 1, tmp_path, obs_mode="state")
    assert demo_files(tmp_path, "PutCubeOnPlate-v1", "pd_ee_delta_pos") == [state]
    data = load_demos([state], n_obs_steps=2, chunk_size=8)
    assert data.num_episodes == 1 and tuple(data.obs.shape[1:]) == (2, 42)
    with pytest.raises(ValueError, match="pd_ee_delta_pos only"):
        generate_demos("PutCubeOnPlate-v1", 2, ["pd_joint_delta_pos"], tmp_path)


def test_scripted_policy_runs_through_the_eval_runner_on_a_visual_variant():
    from eve_gym.eval.config import EvalConfig
    from eve_gym.eval.presets import ARMS
    from eve_gym.eval.runner import ArmRuntime, run_episode
    from eve_gym.runs import validate_record

    name = "PutCubeOnPlate-v1@light1+distract2"
    cfg = EvalConfig(tasks=(name,), arms=(ARMS["base"],), episodes=1, num_candidates=4, audit=False,
                     policy="scripted:PutCubeOnPlate-v1")
    rt = ArmRuntime(name, ARMS["base"], cfg, None)
    try:
        assert rt.env.unwrapped.visual_variants == {"light": 1.0, "distract": 2.0}
        rec = run_episode(rt, 0)
    finally:
        rt.close()
    assert rec["error"] is None, rec["error"]
    validate_record(rec)
    assert rec["success_once"]


def test_scripted_policy_candidate_zero_is_the_expert_and_others_spread():
    import eve_gym

    policy = eve_gym.load_policy("scripted:PutSphereInBasket-v1")
    env = _env("PutSphereInBasket-v1")
    try:
        obs, _ = env.reset(seed=2)
    finally:
        env.close()
    g = torch.Generator().manual_seed(0)
    chunks = policy.sample(obs[:, None].float(), 4, generator=g)
    assert tuple(chunks.shape) == (1, 4, 8, 4)
    assert chunks[0, 0, 0, 2] < 0  # the first move of the expert is down toward the ball
    assert float((chunks[0, 1:] - chunks[0, :1]).abs().max()) > 0.01
    with pytest.raises(KeyError, match="no scripted expert"):
        eve_gym.load_policy("scripted:PickCube-v1")
