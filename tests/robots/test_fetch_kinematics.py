"""Tests for eve_gym.robots.fetch_kinematics: pure maths, then FK pinned to the simulator's link poses."""

from __future__ import annotations

import numpy as np
import pytest

from eve_gym.robots.fetch_kinematics import (
    ARM_SLICE,
    CHAIN_JOINTS,
    MANISKILL_QPOS_ORDER,
    FetchKinematics,
    chain_qpos,
    dls_step,
    rotation_error,
)

REST = np.array([0, 0, 0, 0.386, 0, -0.370, 0.562, -1.032, 0.695, 0.955, -0.1, 2.077, 0, 0.015, 0.015])


@pytest.fixture(scope="module")
def kin() -> FetchKinematics:
    return FetchKinematics()


def test_chain_is_base_torso_arm(kin: FetchKinematics) -> None:
    assert tuple(kin.joint_names) == CHAIN_JOINTS
    assert chain_qpos(REST).shape == (11,)
    with pytest.raises(ValueError, match="15 joints"):
        chain_qpos(np.zeros(13))


def test_jacobian_matches_finite_differences(kin: FetchKinematics) -> None:
    q = chain_qpos(REST) + 0.05
    jac = kin.jacobian(q)
    eps = 1e-6
    for j in range(11):
        dq = np.zeros(11)
        dq[j] = eps
        num = (kin.fk(q + dq)[0] - kin.fk(q - dq)[0]) / (2 * eps)
        np.testing.assert_allclose(jac[:3, j], num, atol=1e-5)


def test_dls_ik_reaches_a_reachable_target(kin: FetchKinematics) -> None:
    q = chain_qpos(REST).astype(np.float64)
    start = kin.fk(q)[0]
    target = start + np.array([-0.1, 0.1, -0.15])
    for _ in range(60):
        q[ARM_SLICE] += kin.arm_ik_step(q, target, max_step=0.1)
    assert np.linalg.norm(kin.fk(q)[0] - target) < 2e-3
    # the step respects the per-step bound of pd_joint_delta_pos
    assert np.abs(kin.arm_ik_step(chain_qpos(REST), start + 1.0, max_step=0.1)).max() <= 0.1 + 1e-9


def test_dls_step_and_rotation_error_basics() -> None:
    np.testing.assert_allclose(dls_step(np.eye(3), np.array([2.0, 0, 0]), damping=0.0, max_step=0.5), [0.5, 0, 0])
    # the null-space term leaves the task direction untouched
    step = dls_step(np.array([[1.0, 0.0]]), np.array([0.0]), damping=0.0, nullspace=np.array([1.0, 1.0]))
    np.testing.assert_allclose(step, [0.0, 1.0])
    rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # +90 degrees about z
    np.testing.assert_allclose(rotation_error(np.eye(3), rz), [0, 0, np.pi / 2], atol=1e-9)


@pytest.mark.sim
def test_fk_matches_the_simulator_link_poses(kin: FetchKinematics) -> None:
    """FK of the simulated qpos equals ManiSkill's gripper_link pose, in the robot's root frame,
    after random motions of the arm, torso and base."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401

    env = gym.make("Empty-v1", robot_uids="fetch", control_mode="pd_joint_delta_pos", obs_mode="state",
                   sim_backend="cpu", render_backend="cpu")
    try:
        env.reset(seed=0)
        agent = env.unwrapped.agent
        assert tuple(j.name for j in agent.robot.get_active_joints()) == MANISKILL_QPOS_ORDER
        rng = np.random.default_rng(0)
        for _ in range(4):
            action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            for _ in range(5):
                env.step(action)
            q = agent.robot.get_qpos()[0].numpy()
            pos, quat = kin.fk(chain_qpos(q))
            sim = agent.robot.pose.inv() * agent.tcp.pose
            np.testing.assert_allclose(pos, sim.p[0].numpy(), atol=1e-5)
            # quaternions: equal up to sign
            dot = abs(float(np.dot(quat, sim.q[0].numpy())))
            assert dot > 1 - 1e-6
        assert np.abs(agent.robot.get_qpos()[0, :3].numpy()).max() > 1e-3  # the base did move
    finally:
        env.close()
