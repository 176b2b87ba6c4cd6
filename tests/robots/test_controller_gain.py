"""Tests for eve_gym.robots.controller_gain: the gain fits on real ManiSkill3 envs match the shipped gains."""

from __future__ import annotations

import pytest

from eve_gym.robots.controller_gain import calibrate_ee_gain, calibrate_joint_gain
from eve_gym.robots.panda import EE_DELTA_POS_GAIN, JOINT_DELTA_POS_GAIN


@pytest.mark.sim
def test_calibrate_ee_gain_is_sane_and_predicts_8_step_endpoints():
    result = calibrate_ee_gain(num_episodes=2, steps=24, seed=0)
    assert 0.3 < result["gain"] < 0.5, result
    assert abs(result["gain"] - EE_DELTA_POS_GAIN) < 0.03, result
    assert result["cosine"] > 0.95 and result["median_error_m"] < 0.015, result
    joint = calibrate_joint_gain(num_episodes=1, steps=20, seed=0)
    assert abs(joint["gain"] - JOINT_DELTA_POS_GAIN) < 0.03 and joint["cosine"] > 0.95, joint
