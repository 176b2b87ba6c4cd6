"""Foundation: version, logging, rendering on the CPU, and clear errors for a broken environment."""
from __future__ import annotations

import ast
import logging
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import eve_gym
from eve_gym.envs import MissingAssetError, RenderingUnavailableError, make_env


def test_version_is_a_string():
    assert isinstance(eve_gym.__version__, str) and eve_gym.__version__.count(".") == 2


def _library_modules():
    root = Path(eve_gym.__file__).parent
    return sorted(root.rglob("*.py"))


def test_library_logs_through_named_loggers():
    """No module logs on the root logger or configures logging at import; loggers are named by module."""
    bad = []
    for path in _library_modules():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "logging"
                    and node.func.attr in ("debug", "info", "warning", "error", "exception", "critical", "log")):
                bad.append(f"{path.name}:{node.lineno} logging.{node.func.attr}() (root logger)")
        for node in tree.body:  # module level: configuring logging belongs to entry points only
            call = node.value if isinstance(node, ast.Expr) else None
            if (isinstance(call, ast.Call) and isinstance(call.func, ast.Attribute)
                    and call.func.attr == "basicConfig"):
                bad.append(f"{path.name}:{node.lineno} logging.basicConfig at import")
            if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "logger" for t in node.targets):
                src = ast.unparse(node.value)
                if src != "logging.getLogger(__name__)":
                    bad.append(f"{path.name}:{node.lineno} logger = {src}")
    assert bad == []


def test_library_warning_reaches_the_module_logger(caplog):
    from eve_gym.eval.build import load_threshold

    class NoCheckpoint:
        checkpoint_dir = None

    with caplog.at_level(logging.WARNING, logger="eve_gym"):
        value, source = load_threshold(NoCheckpoint(), "per_step", None, 8)
    assert source == "default (uncalibrated)"
    assert [r.name for r in caplog.records] == ["eve_gym.eval.build"]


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
