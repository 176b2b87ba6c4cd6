"""Distribution shifts on real ManiSkill3 envs: each one changes what it says, by seed, and only that."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from eve_gym.tasks import get_task
from eve_gym.tasks.adapters import make_task_env
from eve_gym.tasks.shifts import parse_shift

MODE = "pd_ee_delta_pos"


def test_parse_every_shift_token():
    assert parse_shift("table-0.03+size1.5+mass5+fric0.1+goal0.08+cam0.02") == {
        "table_height": -0.03, "object_scale": 1.5, "mass_scale": 5.0, "friction": 0.1, "goal_offset": 0.08,
        "camera_jitter": 0.02}


@pytest.mark.parametrize("bad", ["size0", "mass-2", "goal-0.1", "fricx", "tilt3", "size1.2.3"])
def test_bad_shift_values_are_refused_with_the_token(bad):
    with pytest.raises(ValueError, match=bad.split("-")[0][:4]):
        parse_shift(bad)


def _reset(name: str, seed: int = 3, **kwargs):
    task, env = make_task_env(name, MODE, **kwargs)
    obs, info = env.reset(seed=seed, options=dict(reconfigure=True))
    return task, env, obs, info


@pytest.mark.sim
def test_table_height_moves_the_robot_not_the_scene_and_does_not_compound():
    _, nominal, obs0, _ = _reset("PickCube-v1")
    _, env, obs1, info = _reset("PickCube-v1@table0.04")
    try:
        u0, u = nominal.unwrapped, env.unwrapped
        assert float(u.agent.robot.pose.p[0, 2]) == pytest.approx(-0.04, abs=1e-6)
        # the TCP (and so the observation) is 4 cm lower; the cube and goal did not move
        np.testing.assert_allclose(u.agent.tcp.pose.p - u0.agent.tcp.pose.p, [[0, 0, -0.04]], atol=1e-5)
        torch.testing.assert_close(u.cube.pose.p, u0.cube.pose.p)
        assert not torch.equal(obs0, obs1) and "success" in info
        env.reset(seed=4)  # no reconfiguration: the shift is re-applied, not added up
        assert float(u.agent.robot.pose.p[0, 2]) == pytest.approx(-0.04, abs=1e-6)
        for _ in range(5):
            env.step(torch.zeros(1, 4))
        assert float(u.cube.pose.p[0, 2]) == pytest.approx(0.02, abs=2e-3)  # the cube still rests on the table
    finally:
        nominal.close()
        env.close()


@pytest.mark.sim
def test_object_size_rebuilds_the_cube_and_the_oracle_reads_it():
    task, env, _, _ = _reset("PickCube-v1@size1.5")
    try:
        u = env.unwrapped
        assert u.spec.id == "PickCube-size1.5-v1"
        shape = u.cube._bodies[0].get_collision_shapes()[0]
        np.testing.assert_allclose(shape.half_size, [0.03] * 3, atol=1e-6)
        assert float(u.cube.pose.p[0, 2]) == pytest.approx(0.03, abs=1e-5)  # placed on the table at its size
        assert task.state(u, 0)["half_size"] == pytest.approx(0.03)
    finally:
        env.close()
    with pytest.raises(ValueError, match="StackCube"):
        make_task_env("StackCube-v1@size1.5", MODE)


@pytest.mark.sim
def test_mass_scale_applies_once_per_build_and_friction_sets_the_material():
    _, env, _, _ = _reset("PickCube-v1@mass10+fric0.05")
    try:
        u = env.unwrapped
        body = u.cube._bodies[0]
        assert body.mass == pytest.approx(0.064 * 10, rel=1e-4)
        env.reset(seed=5)  # same actors: not scaled twice
        assert u.cube._bodies[0].mass == pytest.approx(0.64, rel=1e-4)
        env.reset(seed=5, options=dict(reconfigure=True))  # rebuilt actors: scaled once again
        body = u.cube._bodies[0]
        assert body.mass == pytest.approx(0.64, rel=1e-4)
        mat = body.get_collision_shapes()[0].physical_material
        assert (mat.static_friction, mat.dynamic_friction) == pytest.approx((0.05, 0.05))
    finally:
        env.close()


@pytest.mark.sim
def test_goal_offset_moves_the_marker_by_its_distance_deterministically_by_seed():
    _, nominal, _, _ = _reset("PushCube-v1")
    goals = []
    try:
        for seed in (3, 3, 4):
            _, env, obs, info = _reset("PushCube-v1@goal0.06", seed=seed)
            goals.append(env.unwrapped.goal_region.pose.p.clone())
            env.close()
        nominal.reset(seed=3, options=dict(reconfigure=True))
        delta = goals[0] - nominal.unwrapped.goal_region.pose.p
        assert float(torch.linalg.norm(delta[0, :2])) == pytest.approx(0.06, abs=1e-5)
        assert abs(float(delta[0, 2])) < 1e-6
        torch.testing.assert_close(goals[0], goals[1])
        assert not torch.allclose(goals[0], goals[2])
    finally:
        nominal.close()
    with pytest.raises(ValueError, match="marker"):
        _reset("StackCube-v1@goal0.05")


@pytest.mark.sim
def test_camera_jitter_moves_the_verifier_camera_and_its_parameters_follow():
    task, _ = get_task("PickCube-v1")
    _, nominal, _, _ = _reset("PickCube-v1", sensor_size=64)
    _, env, _, _ = _reset("PickCube-v1@cam0.05", sensor_size=64)
    try:
        u0, u = nominal.unwrapped, env.unwrapped
        p0 = u0.get_sensor_params()[task.camera]["extrinsic_cv"]
        p1 = u.get_sensor_params()[task.camera]["extrinsic_cv"]
        assert not torch.allclose(p0, p1, atol=1e-3)  # the projection uses the jittered camera
        img0 = u0.get_sensor_images()[task.camera]["rgb"].float()
        img1 = u.get_sensor_images()[task.camera]["rgb"].float()
        assert (img0 - img1).abs().mean() > 1.0
        env.reset(seed=3, options=dict(reconfigure=True))  # same seed, same camera
        torch.testing.assert_close(u.get_sensor_params()[task.camera]["extrinsic_cv"], p1)
        env.reset(seed=9)
        assert not torch.allclose(u.get_sensor_params()[task.camera]["extrinsic_cv"], p1)
    finally:
        nominal.close()
        env.close()


@pytest.mark.sim
def test_action_noise_is_the_same_for_the_same_episode_seed():
    actions = []
    for name in ("PickCube-v1@anoise0.3", "PickCube-v1@anoise0.3", "PickCube-v1"):
        _, env, _, _ = _reset(name, seed=11)
        u = env.unwrapped
        env.step(torch.zeros(1, 4))
        actions.append(u.agent.tcp.pose.p.clone())
        env.close()
    torch.testing.assert_close(actions[0], actions[1])
    assert not torch.allclose(actions[0], actions[2], atol=1e-4)


@pytest.mark.sim
def test_fetch_base_spawn_noise_widens_the_base_pose_and_is_refused_on_a_panda_task():
    """``basexy`` / ``baseyaw`` reach FetchHomeEnv's spawn: with 0 the base sits at the nominal standoff (x, y, yaw
    the same for every seed); with noise the spread follows the value; same seed, same pose."""
    assert parse_shift("basexy0.3+baseyaw0.6") == {"base_xy_noise": 0.3, "base_yaw_noise": 0.6}

    def base_poses(name, seeds=(0, 1, 2, 3, 4, 5)):
        task, env = make_task_env(name, "pd_joint_delta_pos", render_mode=None)
        try:
            out = []
            for s in seeds:
                env.reset(seed=s, options=dict(reconfigure=True))
                out.append(env.unwrapped.agent.robot.get_qpos()[0, :3].numpy().copy())
            return np.stack(out)
        finally:
            env.close()

    still = base_poses("FetchPick-v1@basexy0+baseyaw0")
    wide = base_poses("FetchPick-v1@basexy0.3+baseyaw0.6")
    again = base_poses("FetchPick-v1@basexy0.3+baseyaw0.6", seeds=(0,))
    assert np.allclose(wide[0], again[0])
    # per seed, the noisy base's offset from the noise-free one (the same seed places the same target)
    assert np.abs(wide - still)[:, :2].max() > 0.05 and np.abs(wide - still)[:, :2].max() <= 0.3 * np.sqrt(2) + 1e-6
    assert np.abs(wide - still)[:, 2].max() > 0.1 and np.abs(wide - still)[:, 2].max() <= 0.6 + 1e-6
    with pytest.raises(ValueError, match="does not apply to PickCube-v1"):
        make_task_env("PickCube-v1@basexy0.1", MODE, render_mode=None)


@pytest.mark.sim
def test_drawer_damping_shift_slows_a_sliding_drawer_and_is_refused_on_a_panda_task():
    """``ddamp`` reaches the Fetch cabinet's drawer joint: a drawer set sliding at 0.3 m/s travels 4.3 cm in 10 steps
    nominally (damping 5 N s/m) and under half that with 10x the damping; a Panda task refuses it."""
    assert parse_shift("ddamp10+qpos0.1") == {"drawer_damping_scale": 10.0, "robot_init_qpos_noise": 0.1}

    def travel(name):
        task, env = make_task_env(name, "pd_joint_delta_pos", render_mode=None)
        try:
            env.reset(seed=0, options=dict(reconfigure=True))
            u = env.unwrapped
            qpos, qvel = u.cabinet.get_qpos().clone(), u.cabinet.get_qvel().clone()
            qpos[:, 0], qvel[:, 0] = 0.05, 0.3
            u.cabinet.set_qpos(qpos)
            u.cabinet.set_qvel(qvel)
            for _ in range(10):
                env.step(torch.zeros(1, 13))
            return float(u.drawer_qpos[0]) - 0.05
        finally:
            env.close()

    nominal, damped, again = travel("FetchOpen-v1"), travel("FetchOpen-v1@ddamp10"), travel("FetchOpen-v1@ddamp1")
    assert nominal > 0.03 and damped < 0.5 * nominal  # measured 0.043 m and 0.009 m
    assert again == pytest.approx(nominal, abs=1e-6)  # ddamp1 is the nominal drawer
    with pytest.raises(ValueError, match="does not apply to PickCube-v1"):
        make_task_env("PickCube-v1@ddamp2", MODE, render_mode=None)
