"""Tests for eve_gym.training.dataset.load_demos on synthetic ManiSkill-layout ``.h5`` files.

Layout written here (what ``replay_trajectory -o state`` produces): one group ``traj_<i>`` per
episode, holding ``obs`` (T+1, D) float32, ``actions`` (T, A) float32 and ``success`` (T,) bool.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from eve_gym.training.dataset import DemoDataset, load_demos

D, A, GRASP = 5, 3, 4  # the is_grasped flag sits at obs index 4; the gripper is action index -1




def episode(t_len: int, offset: float, success: bool = True) -> dict[str, np.ndarray]:
    """obs[t] = offset + t (+ 0.1 d per dim d), actions[t] = offset + t + 0.01 a; is_grasped stale at t=0."""
    obs = offset + np.arange(t_len + 1, dtype=np.float32)[:, None] + 0.1 * np.arange(D, dtype=np.float32)
    obs[:, GRASP] = 1.0
    obs[0, GRASP] = 0.0  # the previous episode's value, carried over by the replay
    act = offset + np.arange(t_len, dtype=np.float32)[:, None] + 0.01 * np.arange(A, dtype=np.float32)
    succ = np.zeros(t_len, bool)
    succ[-1] = success
    return {"obs": obs, "actions": act, "success": succ}


def write_h5(path: Path, episodes: list[dict[str, np.ndarray]]) -> Path:
    with h5py.File(path, "w") as f:
        for i, ep in enumerate(episodes):
            g = f.create_group(f"traj_{i}")
            for k, v in ep.items():
                g.create_dataset(k, data=v)
    return path


@pytest.fixture
def demo_file(tmp_path: Path) -> Path:
    return write_h5(
        tmp_path / "trajectory.state.pd_ee_delta_pos.cpu.h5",
        [episode(6, 0.0), episode(4, 100.0, success=False), episode(5, 200.0)],
    )


def test_window_count_shapes_and_dtypes(demo_file):
    data = load_demos([demo_file], n_obs_steps=2, chunk_size=4)
    assert isinstance(data, DemoDataset)
    assert data.num_episodes == 2 and len(data) == 6 + 5  # one window per action of each successful demo
    assert data.obs.shape == (11, 2, D) and data.actions.shape == (11, 4, A)
    assert data.obs.dtype == torch.float32 and data.actions.dtype == torch.float32


def test_unsuccessful_demos_are_skipped(demo_file):
    data = load_demos([demo_file], n_obs_steps=2, chunk_size=4)
    first = data.obs[..., 0]  # obs[t, 0] = offset + t identifies the demo
    assert not ((first >= 100) & (first < 200)).any()
    assert (first[:6] < 100).all() and (first[6:] >= 200).all()  # the third demo follows the first directly


def test_missing_success_counts_as_successful(tmp_path):
    ep = episode(3, 0.0)
    del ep["success"]
    assert load_demos([write_h5(tmp_path / "d.h5", [ep])], n_obs_steps=2, chunk_size=4).num_episodes == 1


def test_windows_follow_diffusion_policy_convention(demo_file):
    """Window t holds obs [t-1, t] and actions [t-1, t-1+H): the chunk starts at the oldest observation."""
    data = load_demos([demo_file], n_obs_steps=2, chunk_size=4)
    ep = episode(6, 0.0)
    for t in range(1, 3):
        np.testing.assert_array_equal(data.obs[t].numpy()[:, :GRASP], ep["obs"][t - 1 : t + 1, :GRASP])
        np.testing.assert_array_equal(data.actions[t].numpy(), ep["actions"][t - 1 : t + 3])


def test_start_padding_repeats_first_obs_and_action(demo_file):
    data = load_demos([demo_file], n_obs_steps=3, chunk_size=4, is_grasped_index=GRASP)
    ep = episode(6, 0.0)
    first_obs = ep["obs"][0].copy()
    first_obs[GRASP] = ep["obs"][1, GRASP]
    np.testing.assert_array_equal(data.obs[0].numpy(), np.stack([first_obs] * 3))
    np.testing.assert_array_equal(data.actions[0].numpy(), ep["actions"][[0, 0, 0, 1]])
    np.testing.assert_array_equal(data.obs[1].numpy()[:2], np.stack([first_obs] * 2))
    np.testing.assert_array_equal(data.actions[1].numpy(), ep["actions"][[0, 0, 1, 2]])


def test_end_padding_is_zero_motion_with_last_gripper(demo_file):
    data = load_demos([demo_file], n_obs_steps=2, chunk_size=4)
    ep = episode(6, 0.0)
    last = data.actions[5].numpy()  # window of the last action: rows [a4, a5, pad, pad]
    np.testing.assert_array_equal(last[:2], ep["actions"][4:6])
    np.testing.assert_array_equal(last[2:, :-1], np.zeros((2, A - 1), np.float32))
    np.testing.assert_array_equal(last[2:, -1], np.full(2, ep["actions"][-1, -1]))


def test_end_padding_without_gripper_is_all_zero(demo_file):
    data = load_demos([demo_file], n_obs_steps=2, chunk_size=4, gripper_index=None)
    np.testing.assert_array_equal(data.actions[5, 2:].numpy(), np.zeros((2, A), np.float32))


def test_final_observation_is_not_a_window(demo_file):
    """obs has T+1 rows; the last (after the final action) conditions nothing."""
    data = load_demos([demo_file], n_obs_steps=2, chunk_size=4)
    assert data.obs[:6, -1, 0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]


def test_is_grasped_fix_copies_second_observation(demo_file):
    fixed = load_demos([demo_file], n_obs_steps=2, chunk_size=4, is_grasped_index=GRASP)
    raw = load_demos([demo_file], n_obs_steps=2, chunk_size=4)
    assert fixed.obs[0, :, GRASP].tolist() == [1.0, 1.0]
    assert raw.obs[0, :, GRASP].tolist() == [0.0, 0.0]
    torch.testing.assert_close(fixed.obs[..., :GRASP], raw.obs[..., :GRASP])  # nothing else changes
    assert (fixed.obs[1:6, -1, GRASP] == 1.0).all()


def test_num_demos_limits_successful_episodes_across_files(demo_file, tmp_path):
    second = write_h5(tmp_path / "second.h5", [episode(3, 500.0)])
    assert load_demos([demo_file, second], n_obs_steps=2, chunk_size=4, num_demos=1).num_episodes == 1
    both = load_demos([demo_file, second], n_obs_steps=2, chunk_size=4)
    assert both.num_episodes == 3 and len(both) == 6 + 5 + 3


def test_episodes_are_read_in_numeric_order(tmp_path):
    """traj_10 comes after traj_2 (h5 lists keys alphabetically)."""
    path = tmp_path / "d.h5"
    with h5py.File(path, "w") as f:
        for i in (10, 2):
            for k, v in episode(2, float(i)).items():
                f.create_dataset(f"traj_{i}/{k}", data=v)
    data = load_demos([path], n_obs_steps=1, chunk_size=2)
    assert data.obs[:, 0, 0].tolist() == [2.0, 3.0, 10.0, 11.0]


def test_no_successful_demos_raises(tmp_path):
    path = write_h5(tmp_path / "fail.h5", [episode(3, 0.0, success=False)])
    with pytest.raises(ValueError, match="no successful demos"):
        load_demos([path], n_obs_steps=2, chunk_size=4)


def test_a_corrupt_demo_file_is_named_with_the_fix(tmp_path):
    """A truncated h5 (a demo run killed mid-write: FetchOpen-v1's first demo file was one) is a ValueError naming
    the file, not h5py's bare OSError from inside the loader."""
    good = write_h5(tmp_path / "a.h5", [episode(6, 0.0)])
    bad = tmp_path / "b.h5"
    bad.write_bytes(good.read_bytes()[:600])  # the header survives, the objects do not
    with pytest.raises(ValueError, match=r"b\.h5: not a readable HDF5 demo file .*eve-demos"):
        load_demos([good, bad], n_obs_steps=2, chunk_size=4, is_grasped_index=GRASP)
