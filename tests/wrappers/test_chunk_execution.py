"""Tests for eve_gym.wrappers.ChunkExecution: executed rows, rewards, early stop, history, partial reset."""

from __future__ import annotations

import pytest
import torch

from eve_gym.testing import FakeChunkEnv
from eve_gym.wrappers import ChunkExecution
from tests.helpers import RecordSteps


def distinct_chunk(b: int, h: int, a: int = 2) -> torch.Tensor:
    """chunk[b, h, a] = 0.1 h + 0.01 a + 0.001 b, so every row of every env is recognisable."""
    return (0.1 * torch.arange(h)[None, :, None] + 0.01 * torch.arange(a)[None, None, :]
            + 0.001 * torch.arange(b)[:, None, None]).float()


@pytest.mark.parametrize(("chunk_size", "n_action_steps", "action_offset"), [(4, 2, 0), (6, 3, 2), (5, 5, 0)])
def test_chunk_execution_executes_exactly_rows_offset_to_offset_plus_n(chunk_size, n_action_steps,
                                                                        action_offset):
    rec = RecordSteps(FakeChunkEnv(num_envs=2))
    env = ChunkExecution(rec, chunk_size=chunk_size, n_action_steps=n_action_steps,
                         action_offset=action_offset)
    env.reset(seed=0)
    chunk = distinct_chunk(2, chunk_size)
    _, _, _, _, info = env.step(chunk)
    executed = torch.stack(rec.actions, dim=1)  # (B, n, A)
    rows = chunk[:, action_offset:action_offset + n_action_steps]
    torch.testing.assert_close(executed, rows, rtol=0, atol=0)
    assert info["eve"]["chunk"]["steps"].tolist() == [n_action_steps] * 2
    assert info["eve"]["chunk"]["steps"].dtype == torch.long


def test_chunk_execution_sums_rewards_over_the_executed_steps():
    rec = RecordSteps(FakeChunkEnv(num_envs=2))
    env = ChunkExecution(rec, chunk_size=6, n_action_steps=4)
    env.reset(seed=1)
    _, reward, _, _, _ = env.step(-0.5 * torch.ones(2, 6, 2))
    assert len(rec.rewards) == 4
    torch.testing.assert_close(reward, torch.stack(rec.rewards).sum(0), rtol=1e-6, atol=1e-6)
    assert reward.shape == (2,) and reward.dtype == torch.float32


def test_chunk_execution_stops_at_termination_mid_chunk():
    rec = RecordSteps(FakeChunkEnv(num_envs=2))
    env = ChunkExecution(rec, chunk_size=4, n_action_steps=4)
    env.reset(seed=0)
    rec.unwrapped.pos[0] = torch.tensor([0.1, 0.1])  # one step of action -1 lands env 0 on the goal
    _, _, term, trunc, info = env.step(-torch.ones(2, 4, 2))
    assert term.tolist() == [True, False] and not trunc.any()
    assert len(rec.actions) == 1  # no env is stepped past an episode end
    assert info["eve"]["chunk"]["steps"].tolist() == [1, 1]
    assert info["success"].tolist() == [True, False]


def test_chunk_execution_stops_at_truncation_mid_chunk():
    rec = RecordSteps(FakeChunkEnv(num_envs=1, max_episode_steps=3))
    env = ChunkExecution(rec, chunk_size=8, n_action_steps=4)
    env.reset(seed=0)
    _, _, term, trunc, info = env.step(torch.zeros(1, 8, 2))
    assert trunc.tolist() == [True] and not term.any()
    assert len(rec.actions) == 3
    assert info["eve"]["chunk"]["steps"].tolist() == [3]


def test_chunk_execution_obs_history_is_oldest_first():
    rec = RecordSteps(FakeChunkEnv(num_envs=2))
    env = ChunkExecution(rec, chunk_size=4, n_action_steps=2, n_obs_steps=3)
    obs0, _ = env.reset(seed=0)
    assert env.obs_history.shape == (2, 3, 2)
    torch.testing.assert_close(env.obs_history, obs0[:, None].expand(2, 3, 2), rtol=0, atol=0)
    obs, *_ = env.step(0.3 * torch.ones(2, 4, 2))
    expected = torch.stack([obs0, rec.obs[0], rec.obs[1]], dim=1)
    torch.testing.assert_close(env.obs_history, expected, rtol=0, atol=0)
    torch.testing.assert_close(env.obs_history[:, -1], obs, rtol=0, atol=0)
    env.step(0.3 * torch.ones(2, 4, 2))
    expected = torch.stack([rec.obs[1], rec.obs[2], rec.obs[3]], dim=1)
    torch.testing.assert_close(env.obs_history, expected, rtol=0, atol=0)


def test_chunk_execution_partial_reset_touches_only_the_reset_row():
    env = ChunkExecution(FakeChunkEnv(num_envs=2), chunk_size=4, n_action_steps=2, n_obs_steps=2)
    env.reset(seed=0)
    env.step(0.2 * torch.ones(2, 4, 2))
    before_hist = env.obs_history.clone()
    before_replan = env.replan.clone()
    obs, info = env.reset(options={"env_idx": [1]})
    torch.testing.assert_close(env.obs_history[0], before_hist[0], rtol=0, atol=0)
    torch.testing.assert_close(env.obs_history[1], obs[1][None].expand(2, 2), rtol=0, atol=0)
    assert not torch.equal(env.obs_history[1], before_hist[1])
    assert before_replan.tolist() == [1, 1]
    assert env.replan.tolist() == [1, 0]
    assert info["eve"]["chunk"]["replan"].tolist() == [1, 0]


def test_chunk_execution_counts_replans_and_resets_them():
    env = ChunkExecution(FakeChunkEnv(num_envs=1), chunk_size=4, n_action_steps=2)
    env.reset(seed=0)
    for _ in range(3):
        *_, info = env.step(torch.zeros(1, 4, 2))
    assert info["eve"]["chunk"]["replan"].tolist() == [3]
    _, info = env.reset(seed=0)
    assert info["eve"]["chunk"]["replan"].tolist() == [0] and info["eve"]["chunk"]["steps"].tolist() == [0]


def test_chunk_execution_action_space_is_a_batched_chunk():
    env = ChunkExecution(FakeChunkEnv(num_envs=3), chunk_size=5, n_action_steps=2)
    assert env.action_space.shape == (3, 5, 2)
    assert env.observation_space == env.env.observation_space


def test_chunk_execution_accepts_an_unbatched_chunk_for_one_env():
    rec = RecordSteps(FakeChunkEnv(num_envs=1))
    env = ChunkExecution(rec, chunk_size=4, n_action_steps=2)
    env.reset(seed=0)
    env.step(distinct_chunk(1, 4)[0])
    torch.testing.assert_close(torch.stack(rec.actions, 1), distinct_chunk(1, 4)[:, :2], rtol=0, atol=0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"chunk_size": 0, "n_action_steps": 1}, "`chunk_size` must be >= 1, got 0"),
        ({"chunk_size": 4, "n_action_steps": 0}, "`n_action_steps` must be >= 1, got 0"),
        ({"chunk_size": 4, "n_action_steps": 2, "n_obs_steps": 0}, "`n_obs_steps` must be >= 1, got 0"),
        ({"chunk_size": 4, "n_action_steps": 3, "action_offset": 2},
         "must be <= `chunk_size`, got 2 \\+ 3 > 4"),
        ({"chunk_size": 4, "n_action_steps": 5}, "must be <= `chunk_size`"),
        ({"chunk_size": 4, "n_action_steps": 2, "action_offset": -1}, "`action_offset` must be >= 0, got -1"),
    ],
)
def test_chunk_execution_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ChunkExecution(FakeChunkEnv(), **kwargs)


@pytest.mark.parametrize("shape", [(2, 3, 2), (1, 4, 2), (4, 2)])
def test_chunk_execution_rejects_a_chunk_of_the_wrong_shape(shape):
    env = ChunkExecution(FakeChunkEnv(num_envs=2), chunk_size=4, n_action_steps=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"chunk must be \(2, 4, A\)"):
        env.step(torch.zeros(shape))


def test_chunk_execution_publishes_a_copy_of_the_observation_history_in_the_contract():
    """info["eve"]["chunk"]["obs_history"] is what the policy conditions on, and a copy: a later partial
    reset (which writes rows of the attribute in place) leaves a published history unchanged."""
    env = ChunkExecution(FakeChunkEnv(num_envs=2), chunk_size=4, n_action_steps=2, n_obs_steps=2)
    _, info = env.reset(seed=0)
    assert torch.equal(info["eve"]["chunk"]["obs_history"], env.obs_history)
    _, _, _, _, info = env.step(distinct_chunk(2, 4))
    published = info["eve"]["chunk"]["obs_history"]
    before = published.clone()
    assert published.shape == (2, 2, 2) and torch.equal(published, env.obs_history)
    env.reset(options={"env_idx": [0]})
    assert not torch.equal(env.obs_history, before) and torch.equal(published, before)
