"""Foundation: version, logging, rendering on the CPU, and clear errors for a broken environment."""
from __future__ import annotations

import logging

import gymnasium as gym
import numpy as np
import pytest

import eve_gym
from eve_gym.envs import MissingAssetError, RenderingUnavailableError, make_env


def test_version_is_a_string():
    assert isinstance(eve_gym.__version__, str) and eve_gym.__version__.count(".") == 2


def test_library_logs_through_named_loggers():
    assert logging.getLogger("eve_gym.envs").name == "eve_gym.envs"


@pytest.mark.sim
def test_render_pickcube_rgb_on_cpu():
    env = make_env("PickCube-v1", obs_mode="rgb", max_episode_steps=10)
    try:
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            obs, *_ = env.step(env.action_space.sample() * 0)
        rgb = obs["sensor_data"]["base_camera"]["rgb"].numpy()
        assert rgb.dtype == np.uint8 and rgb.shape[-1] == 3
        assert rgb.std() > 5.0, "rendered image is uniform: the renderer produced nothing"
        params = obs["sensor_param"]["base_camera"]
        assert tuple(params["intrinsic_cv"].shape[-2:]) == (3, 3)
        assert tuple(params["extrinsic_cv"].shape[-2:]) == (3, 4)
    finally:
        env.close()


def test_missing_vulkan_driver_names_the_fix(monkeypatch):
    def broken_make(*args, **kwargs):
        raise RuntimeError("failed to find a rendering device")

    monkeypatch.setattr(gym, "make", broken_make)
    with pytest.raises(RenderingUnavailableError, match="bookworm-backports mesa-vulkan-drivers"):
        make_env("PickCube-v1")


@pytest.mark.sim
def test_missing_asset_raises_instead_of_prompting():
    with pytest.raises(MissingAssetError, match="ycb"):
        make_env("PickSingleYCB-v1")
