"""The Fetch subtask envs (eve_gym.tasks.fetch_home) and their scripted expert, on real ManiSkill3 envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import eve_gym.tasks.adapters  # noqa: F401  (registers eve_gym's envs, the Fetch subtasks among them)
from eve_gym.tasks.adapters import TASKS
from eve_gym.tasks.fetch_home import REST_QPOS

pytestmark = pytest.mark.sim


def _make(env_id: str, **kwargs) -> gym.Env:
    return gym.make(env_id, obs_mode=kwargs.pop("obs_mode", "state"), sim_backend="cpu", render_backend="cpu",
                    **kwargs)


@pytest.mark.parametrize("env_id", ["FetchPick-v1", "FetchOpen-v1"])
def test_env_builds_offline_with_ms_hab_obs_and_control_split(env_id: str) -> None:
    env = _make(env_id, obs_mode="state_dict")
    try:
        obs, info = env.reset(seed=0)
        extra = obs["extra"]
        assert {"tcp_pose_wrt_base", "obj_pose_wrt_base", "is_grasped"} <= set(extra)
        assert extra["tcp_pose_wrt_base"].shape == (1, 7) and extra["is_grasped"].shape == (1, 1)
        assert obs["agent"]["qpos"].shape == (1, 15)
        base = env.unwrapped
        assert base.control_mode == "pd_joint_delta_pos" and env.action_space.shape == (13,)
        controllers = base.agent.controller.controllers
        split = {name: int(np.prod(c.single_action_space.shape)) for name, c in controllers.items()}
        assert split == {"arm": 7, "gripper": 1, "body": 3, "base": 2}
        assert {"fetch_head", "fetch_hand"} <= set(base._sensors)
        for key in ("success", "is_grasped", "ee_rest", "robot_rest", "is_static", "articulation_open"):
            assert key in info
        assert not bool(info["success"][0])
        task = TASKS[env_id]
        target, grip, phase = task.oracle(task.state(base, 0))
        assert phase in ("approach", "pre-grasp", "reach-handle") and grip == 1.0 and target.shape == (3,)
        # spawn noise: two seeds put the base in different places
        q0 = base.agent.robot.get_qpos()[0, :3].clone()
        env.reset(seed=1)
        assert torch.linalg.norm(base.agent.robot.get_qpos()[0, :3] - q0) > 1e-3
    finally:
        env.close()


@pytest.mark.slow
def test_cameras_render_fetch_head_and_hand() -> None:
    env = _make("FetchPick-v1", obs_mode="rgb")
    try:
        obs, _ = env.reset(seed=0)
        for cam in ("fetch_head", "fetch_hand"):
            rgb = obs["sensor_data"][cam]["rgb"]
            assert rgb.shape == (1, 128, 128, 3)
            assert int(rgb.float().std()) > 0  # not a blank frame
    finally:
        env.close()


def _hold_rest(env: gym.Env, steps: int) -> dict:
    """Steps with actions that keep the arm, head and torso at the rest keyframe."""
    base = env.unwrapped
    info: dict = {}
    for _ in range(steps):
        q = base.agent.robot.get_qpos()[0].numpy()
        a = np.zeros(13, np.float32)
        a[:7] = np.clip((REST_QPOS[[5, 7, 8, 9, 10, 11, 12]] - q[[5, 7, 8, 9, 10, 11, 12]]) / 0.1, -1, 1)
        a[8:11] = np.clip((REST_QPOS[[4, 6, 3]] - q[[4, 6, 3]]) / 0.1, -1, 1)
        a[7] = 1.0
        *_, info = env.step(a)
    return info


def test_open_success_is_reachable_by_a_scripted_state() -> None:
    """Open's success needs the drawer open AND the robot back at rest and still."""
    env = _make("FetchOpen-v1")
    try:
        env.reset(seed=0)
        info = _hold_rest(env, 40)
        assert bool(info["ee_rest"][0]) and bool(info["robot_rest"][0]) and bool(info["is_static"][0])
        assert not bool(info["success"][0])  # drawer still shut
        base = env.unwrapped
        base.cabinet.set_qpos(base._qlimits()[1][:, None])  # drawer fully open
        info = _hold_rest(env, 3)
        assert bool(info["articulation_open"][0]) and bool(info["success"][0])
    finally:
        env.close()


def _rollout_label(env_id: str, policy: str, seed: int = 0) -> tuple[str, list[str], bool]:
    """Runs the expert ("expert") or zero actions ("still") through EpisodeOutcome with the
    adapter's MS-HAB signals; returns (label, events, success_once) of the first finished episode."""
    from eve_gym.tasks.fetch_expert import FetchExpert
    from eve_gym.wrappers import EpisodeOutcome

    task = TASKS[env_id]
    env = EpisodeOutcome(_make(env_id), subtask=task.subtask, signals=task.signals())
    try:
        env.reset(seed=seed)
        expert = FetchExpert(env) if policy == "expert" else None
        for _ in range(task.horizon):
            action = expert.act() if expert is not None else torch.zeros(1, 13)
            *_, info = env.step(action)
            episode = info["eve"]["episode"]
            if bool(episode["done"][0]):
                return episode["labels"][0], episode["events"][0], bool(episode["success_once"][0])
        raise AssertionError("the episode did not end within the horizon")
    finally:
        env.close()


@pytest.mark.slow
def test_pick_expert_succeeds_and_is_labelled_from_real_events() -> None:
    label, events, success = _rollout_label("FetchPick-v1", "expert")
    assert success
    assert label == "straightforward_success", events
    assert events == ["contact", "grasped", "success"]


@pytest.mark.slow
def test_pick_standing_still_is_a_mobility_failure() -> None:
    label, events, success = _rollout_label("FetchPick-v1", "still")
    assert not success and events == [] and label == "mobility_failure"


@pytest.mark.slow
def test_open_expert_succeeds_and_standing_still_cannot_reach() -> None:
    label, events, success = _rollout_label("FetchOpen-v1", "expert")
    assert success and label == "open_success", events
    assert "opened" in events and "contact" in events
    label, events, success = _rollout_label("FetchOpen-v1", "still")
    assert not success and label == "cant_reach_articulation_failure", events


@pytest.mark.slow
def test_place_expert_releases_at_the_goal() -> None:
    """Place starts with the cube held; the expert lowers it onto the side table and lets go."""
    label, events, success = _rollout_label("FetchPlace-v1", "expert")
    assert success and label == "placed_in_goal_success", events
    assert events[:3] == ["grasped", "obj_at_goal", "released_at_goal"]


@pytest.mark.slow
def test_eve_demos_writes_fetch_expert_demos_where_eve_train_reads(tmp_path) -> None:
    from eve_gym.cli.demos import main
    from eve_gym.training.dataset import load_demos
    from eve_gym.training.demos import demo_files

    main(["--env", "FetchPick-v1", "--num", "1", "--out", str(tmp_path)])
    files = demo_files(tmp_path, "FetchPick-v1", "pd_joint_delta_pos")
    assert len(files) == 1
    data = load_demos(files, n_obs_steps=2, chunk_size=16)
    assert data.num_episodes == 1 and data.actions.shape[-1] == 13 and data.obs.shape[-1] == 45
