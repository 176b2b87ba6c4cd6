"""Tests for eve_gym.tasks.drawer: the OpenDrawer-v1 / CloseDrawer-v1 envs and the scripted controller."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from eve_gym.ops.failure_modes import label_episode
from eve_gym.tasks import drawer
from eve_gym.tasks.signals import ARTICULATION_KEYS, EventSignals

IDS = ("OpenDrawer-v1", "CloseDrawer-v1")
HORIZON = 200


def _make(env_id: str, obs_mode: str = "state"):
    return gym.make(
        env_id, obs_mode=obs_mode, control_mode="pd_ee_delta_pos", sim_backend="cpu", render_backend="cpu"
    )


@pytest.fixture(scope="module")
def envs():
    made = {env_id: _make(env_id) for env_id in IDS}
    yield made
    for env in made.values():
        env.close()


def _rollout(env, steps: int, mode: str | None, signals: EventSignals):
    """Runs the scripted controller; returns (success (T,), signals stacked (T,) each)."""
    success, trace = [], {}
    obs = None
    for _ in range(steps):
        obs, _, _, _, info = env.step(drawer.drawer_controller(env, obs, mode=mode))
        success.append(bool(info["success"][0]))
        for key, value in signals.step(env, info).items():
            trace.setdefault(key, []).append(float(value[0]))
    return np.asarray(success), {key: np.asarray(values) for key, values in trace.items()}


def test_ids_are_registered_with_an_explicit_horizon():
    for env_id in IDS:
        assert gym.spec(env_id).max_episode_steps == HORIZON


@pytest.mark.sim
@pytest.mark.parametrize("env_id", IDS)
def test_drawer_env_resets_with_state_obs_and_predicates(envs, env_id):
    env = envs[env_id]
    obs, info = env.reset(seed=0)
    base = env.unwrapped
    assert obs.shape == (1, env.observation_space.shape[-1]) and torch.isfinite(obs).all()
    q = float(base.drawer_qpos[0])
    assert q == pytest.approx(0.0 if env_id == "OpenDrawer-v1" else drawer.TRAVEL, abs=1e-4)
    for key in ("success", "fail", *ARTICULATION_KEYS):
        assert info[key].shape == (1,), key
    assert not info["success"].any() and not info["fail"].any()
    assert float(info["handle_active_joint_qmin"][0]) == 0.0
    assert float(info["handle_active_joint_qmax"][0]) == pytest.approx(drawer.TRAVEL)
    assert bool(info["articulation_closed"][0]) == (env_id == "OpenDrawer-v1")
    # the handle sits on the drawer front, on the robot's side (the robot base is at x = -0.615);
    # the drawer slides along the cabinet's -x axis, so the handle is q further out
    handle, cabinet = base.handle_pose.p[0], base.cabinet.pose.p[0]
    outward = float((handle - cabinet) @ base.open_direction[0])
    assert outward == pytest.approx(-drawer.HANDLE_GRASP_LOCAL[0] + q, abs=1e-3)
    assert float(handle[2]) == pytest.approx(drawer.HANDLE_Z, abs=1e-3)
    extra = base._get_obs_extra(info)
    assert extra["handle_pose"].shape == (1, 7) and extra["drawer_qpos"].shape == (1, 1)


@pytest.mark.sim
def test_cabinet_pose_is_seeded_and_jittered(envs):
    env = envs["OpenDrawer-v1"]
    poses = []
    for seed in (1, 1, 2):
        env.reset(seed=seed)
        poses.append(env.unwrapped.cabinet.pose.raw_pose[0].clone())
    torch.testing.assert_close(poses[0], poses[1])
    assert not torch.allclose(poses[0], poses[2])
    for seed in range(4):
        env.reset(seed=seed)
        p = env.unwrapped.cabinet.pose.p[0]
        assert abs(float(p[0]) - drawer.CABINET_XY[0]) <= 0.03 + 1e-6
        assert abs(float(p[1]) - drawer.CABINET_XY[1]) <= 0.05 + 1e-6


@pytest.mark.sim
def test_drawer_env_renders_a_non_uniform_base_camera_image():
    # one env only: the first rgb env of a process pays ~8 s of CPU shader compilation
    env = _make("CloseDrawer-v1", obs_mode="rgb")
    obs, _ = env.reset(seed=0)
    rgb = obs["sensor_data"]["base_camera"]["rgb"]
    assert rgb.shape == (1, 128, 128, 3) and rgb.dtype == torch.uint8
    assert rgb.float().std() > 10
    assert obs["extra"]["tcp_pose"].shape == (1, 7) and "handle_pose" not in obs["extra"]
    env.close()


@pytest.mark.sim
def test_scripted_controller_opens_then_closes_and_the_labels_follow(envs):
    env = envs["OpenDrawer-v1"]
    env.reset(seed=0)
    signals = EventSignals("drawer", articulation=True)
    signals.reset()
    # 60 steps of opening: measured first success at step ~30, then the controller holds still
    open_success, opened = _rollout(env, 60, "open", signals)
    assert open_success.any() and open_success[-1]
    label, events = label_episode("open", open_success, opened)
    # the 10 % threshold is crossed on the way to 90 %, so slightly_opened precedes opened
    assert events == ["contact", "slightly_opened", "opened", "success"]
    assert label == "open_success"
    assert opened["is_grasped"][-1] == 1.0 and opened["robot_target_pairwise_force"].max() > 1.0

    # now push it shut in the same episode; as a close episode the segment is a clean success
    _, closing = _rollout(env, 60, "close", signals)
    closed = closing["articulation_closed"].astype(bool)
    assert closed[-1]
    label, events = label_episode("close", closed, closing)
    assert events == ["contact", "slightly_closed", "closed", "success"]
    assert label == "closed_success"
    # and the whole open-then-close episode, as an open episode: it succeeded, then fell back
    # below the 10 % threshold ("closed" after "opened"), which MS-HAB calls dubious
    both = {key: np.concatenate([opened[key], closing[key]]) for key in opened}
    succ = np.concatenate([open_success, closing["articulation_open"].astype(bool)])
    label, events = label_episode("open", succ, both)
    assert events[-1] == "closed" and label == "dubious_success"
    # the grasp never hits anything but the handle with the fingers
    assert both["robot_cumulative_force"][-1] < 1.0


@pytest.mark.sim
def test_scripted_controller_closes_close_drawer(envs):
    env = envs["CloseDrawer-v1"]
    env.reset(seed=1)
    signals = EventSignals("drawer", articulation=True)
    success, trace = _rollout(env, 80, None, signals)  # measured: first success at step ~48
    assert success[-1] and float(env.unwrapped.drawer_qpos[0]) < 0.01 * drawer.TRAVEL
    label, events = label_episode("close", success, trace)
    assert label == "closed_success"
    assert events[0] == "contact"


def test_controller_rejects_an_unknown_mode():
    with pytest.raises(ValueError, match="mode"):
        drawer.drawer_controller(_FakeDrawerEnv(), None, mode="wiggle")


class _FakeDrawerEnv:
    start_open = False

    @property
    def unwrapped(self):
        return self
