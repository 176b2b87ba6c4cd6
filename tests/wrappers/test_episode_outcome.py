"""Tests for eve_gym.wrappers.EpisodeOutcome: success names, counters, partial reset, MS-HAB labels."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from eve_gym.ops.failure_modes import label_code
from eve_gym.testing import FakeChunkEnv
from eve_gym.wrappers import EpisodeOutcome


class ScriptedSuccessEnv(gym.Env):
    """A batched env whose per-step success / termination / reward come from a script (T, B)."""

    metadata = {"render_modes": []}

    def __init__(self, success, terminated=None, reward=None) -> None:
        self.success = torch.as_tensor(success, dtype=torch.bool)
        t, self.num_envs = self.success.shape
        self.terminated = torch.zeros(t, self.num_envs, dtype=torch.bool) if terminated is None else \
            torch.as_tensor(terminated, dtype=torch.bool)
        self.reward = torch.ones(t, self.num_envs) if reward is None else torch.as_tensor(reward).float()
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.num_envs, 2), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.num_envs, 2), np.float32)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return torch.zeros(self.num_envs, 2), {"success": torch.zeros(self.num_envs, dtype=torch.bool)}

    def step(self, action):
        t = self.t
        self.t += 1
        trunc = torch.zeros(self.num_envs, dtype=torch.bool)
        return (torch.zeros(self.num_envs, 2), self.reward[t].clone(), self.terminated[t].clone(), trunc,
                {"success": self.success[t].clone()})


class FakeSignals:
    """MS-HAB signals from a script: each step returns row t of every signal, (B,) tensors."""

    def __init__(self, script: dict[str, list[list[float]]]) -> None:
        self.script = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in script.items()}
        self.t = 0
        self.resets: list[list[int]] = []

    def reset(self, env_idx) -> None:
        self.resets.append(torch.as_tensor(env_idx).tolist())

    def step(self, env, info) -> dict[str, torch.Tensor]:
        out = {k: v[self.t] for k, v in self.script.items()}
        self.t += 1
        return out


def step(env, n: int = 1, b: int = 1):
    for _ in range(n):
        out = env.step(torch.zeros(b, 2))
    return out


def test_episode_outcome_success_once_vs_success_at_end():
    env = EpisodeOutcome(ScriptedSuccessEnv([[False], [True], [False]]))
    _, info = env.reset(seed=0)
    ep = info["eve"]["episode"]
    assert ep["success_once"].tolist() == [False] and ep["success_at_end"].tolist() == [False]
    *_, info = step(env)
    assert info["eve"]["episode"]["success_once"].tolist() == [False]
    *_, info = step(env)
    assert info["eve"]["episode"]["success_once"].tolist() == [True]
    assert info["eve"]["episode"]["success_at_end"].tolist() == [True]
    *_, info = step(env)
    assert info["eve"]["episode"]["success_once"].tolist() == [True]  # once: any step
    assert info["eve"]["episode"]["success_at_end"].tolist() == [False]  # at end: the latest step


def test_episode_outcome_return_length_and_done():
    env = EpisodeOutcome(ScriptedSuccessEnv([[False, False]] * 3, terminated=[[0, 0], [0, 1], [1, 0]],
                                            reward=[[1.0, 2.0], [0.5, 0.25], [1.0, 1.0]]))
    env.reset(seed=0)
    *_, info = step(env, b=2)
    assert info["eve"]["episode"]["done"].tolist() == [False, False]
    *_, info = step(env, b=2)
    ep = info["eve"]["episode"]
    assert ep["done"].tolist() == [False, True]
    torch.testing.assert_close(ep["return"], torch.tensor([1.5, 2.25]))
    assert ep["episode_len"].tolist() == [2, 2] and ep["episode_len"].dtype == torch.long
    assert ep["labels"] == [None, None]  # no signals: nothing to label, but the end is marked
    assert ep["failure_mode"].tolist() == [-1, -1] and ep["_failure_mode"].tolist() == [False, False]


def test_episode_outcome_full_reset_zeroes_the_counters():
    env = EpisodeOutcome(FakeChunkEnv(num_envs=2))
    env.reset(seed=0)
    step(env, 3, b=2)
    _, info = env.reset(seed=1)
    ep = info["eve"]["episode"]
    assert ep["episode_len"].tolist() == [0, 0] and ep["return"].tolist() == [0.0, 0.0]
    assert ep["success_once"].tolist() == [False, False] and ep["done"].tolist() == [False, False]


def test_episode_outcome_partial_reset_touches_only_the_reset_row():
    env = EpisodeOutcome(ScriptedSuccessEnv([[False, False], [True, True], [False, False]],
                                            reward=[[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]]))
    env.reset(seed=0)
    step(env, b=2)
    *_, last = step(env, b=2)
    before = {k: v.clone() for k, v in last["eve"]["episode"].items() if torch.is_tensor(v)}
    _, info = env.reset(options={"env_idx": [1]})
    ep = info["eve"]["episode"]
    assert ep["episode_len"].tolist() == [2, 0]
    assert ep["return"].tolist() == [before["return"][0].item(), 0.0]
    assert ep["success_once"].tolist() == [True, False]
    # the flags the env returned with the last step are not written through by the reset
    assert last["success"].tolist() == [True, True]
    assert last["eve"]["episode"]["success_at_end"].tolist() == [True, True]
    *_, info = step(env, b=2)
    assert info["eve"]["episode"]["episode_len"].tolist() == [3, 1]


def test_episode_outcome_partial_reset_with_a_bool_mask():
    env = EpisodeOutcome(ScriptedSuccessEnv([[0, 0, 0]] * 2))
    env.reset(seed=0)
    step(env, 2, b=3)
    _, info = env.reset(options={"env_idx": torch.tensor([True, False, True])})
    assert info["eve"]["episode"]["episode_len"].tolist() == [0, 2, 0]


PICK_SCRIPT = {  # contact on step 2, grasp on step 3, success on step 4: ['contact', 'grasped', 'success']
    "robot_target_pairwise_force": [[0.0, 0.0], [2.0, 0.0], [2.0, 0.0], [2.0, 0.0]],
    "is_grasped": [[0, 0], [0, 0], [1, 0], [1, 0]],
    "robot_cumulative_force": [[0.0, 0.0], [10.0, 1.0], [20.0, 2.0], [30.0, 3.0]],
}


def test_episode_outcome_labels_the_episode_at_its_end_with_signals():
    signals = FakeSignals(PICK_SCRIPT)
    inner = ScriptedSuccessEnv([[0, 0], [0, 0], [0, 0], [1, 0]], terminated=[[0, 0], [0, 0], [0, 0], [1, 0]])
    env = EpisodeOutcome(inner, subtask="pick", signals=signals)
    _, info = env.reset(seed=0)
    assert signals.resets == [[0, 1]]
    assert "labels" not in info["eve"]["episode"]
    for _ in range(3):
        *_, info = step(env, b=2)
        assert "labels" not in info["eve"]["episode"]
        assert info["eve"]["episode"]["failure_mode"].tolist() == [-1, -1]
    *_, info = step(env, b=2)
    ep = info["eve"]["episode"]
    assert ep["labels"] == ["straightforward_success", None]
    assert ep["events"] == [["contact", "grasped", "success"], None]
    assert ep["failure_mode"].tolist() == [label_code("straightforward_success"), -1]
    assert ep["_failure_mode"].tolist() == [True, False]
    torch.testing.assert_close(ep["cumulative_force"], torch.tensor([30.0, 3.0]))


def test_episode_outcome_cumulative_force_is_nan_without_signals():
    env = EpisodeOutcome(FakeChunkEnv(num_envs=2))
    env.reset(seed=0)
    *_, info = step(env, b=2)
    assert torch.isnan(info["eve"]["episode"]["cumulative_force"]).all()


def test_episode_outcome_partial_reset_resets_the_signals_rows():
    signals = FakeSignals(PICK_SCRIPT)
    env = EpisodeOutcome(ScriptedSuccessEnv([[0, 0]] * 4), subtask="pick", signals=signals)
    env.reset(seed=0)
    step(env, b=2)
    env.reset(options={"env_idx": [1]})
    assert signals.resets == [[0, 1], [1]]
    assert len(env.recorders[0]) == 1 and len(env.recorders[1]) == 0


def test_episode_outcome_requires_a_subtask_with_signals():
    with pytest.raises(ValueError, match="`subtask` is required when `signals` is given"):
        EpisodeOutcome(FakeChunkEnv(), signals=FakeSignals(PICK_SCRIPT))


def test_episode_outcome_leaves_spaces_unchanged():
    inner = FakeChunkEnv(num_envs=2)
    env = EpisodeOutcome(inner)
    assert env.action_space == inner.action_space and env.observation_space == inner.observation_space
