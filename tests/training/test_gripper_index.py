"""eve-train's gripper action dim comes from the agent's controller layout (Fetch: 7, not the base's yaw)."""

from __future__ import annotations

import pytest

from eve_gym.envs import make_env
from eve_gym.training.train import gripper_index


@pytest.mark.sim
@pytest.mark.parametrize(("env_id", "control_mode", "expected"), [
    ("PickCube-v1", "pd_ee_delta_pos", -1),  # arm 3, gripper 1: the last dim, kept as -1 (shipped checkpoints)
    ("FetchPick-v1", "pd_joint_delta_pos", 7),  # arm 7, gripper 1, body 3, base 2
])
def test_gripper_index_follows_the_controller_layout(env_id, control_mode, expected):
    env = make_env(env_id, control_mode=control_mode, render_mode=None)
    try:
        env.reset(seed=0)
        assert gripper_index(env, env.unwrapped.single_action_space) == expected
    finally:
        env.close()
