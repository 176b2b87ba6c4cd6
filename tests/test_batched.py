"""CandidateSampling and STACMonitor on a plain Gymnasium env and on a Gymnasium vector env (numpy)."""
from __future__ import annotations

import gymnasium as gym
import pytest
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from eve_gym.batched import BatchedEnv
from eve_gym.policies.base import PolicyMetadata
from eve_gym.wrappers import nominal_chunk
from tests.helpers import fake_stack


class NoisyPolicy:
    """Chunks = spread * noise around zero (no learning needed for wiring tests)."""

    def __init__(self, action_dim: int = 1, spread: float = 0.5):
        self.spread = spread
        self.metadata = PolicyMetadata(chunk_size=8, n_action_steps=4, n_obs_steps=2, action_offset=1,
                                       action_dim=action_dim, obs_dim=3, control_mode="torque", env_id="Pendulum-v1",
                                       action_low=(-2.0,), action_high=(2.0,), gripper_index=None)

    def sample(self, obs_history, num_samples, *, generator=None, noise=None):
        b = obs_history.shape[0]
        assert obs_history.shape[1] == 2
        return self.spread * torch.randn((b, num_samples, 8, 1), generator=generator)


def _stack(env):
    return fake_stack(NoisyPolicy(), chunk_size=8, n_action_steps=4, num_candidates=6, env=BatchedEnv(env),
                      n_obs_steps=2, monitor={"threshold": 0.0, "mode": "per_step"})


def test_plain_gymnasium_env_gets_a_batch_of_one():
    env = _stack(gym.make("Pendulum-v1", max_episode_steps=20))
    obs, info = env.reset(seed=0)
    assert obs.shape == (1, 3) and info["eve"]["candidates"]["chunks"].shape == (1, 6, 8, 1)
    obs, r, term, trunc, info = env.step(nominal_chunk(info))
    assert r.shape == (1,) and info["eve"]["chunk"]["steps"].tolist() == [4]
    assert bool(info["eve"]["stac"]["_score"][0]) and bool(info["eve"]["stac"]["triggered"][0])
    env.close()


def test_vector_env_is_batched_and_partial_reset_touches_only_that_env():
    vec = SyncVectorEnv([lambda: gym.make("Pendulum-v1", max_episode_steps=20)] * 2,
                        autoreset_mode=AutoresetMode.DISABLED)
    env = _stack(vec)
    obs, info = env.reset(seed=0)
    assert obs.shape == (2, 3)
    _, _, _, _, info = env.step(nominal_chunk(info))
    hist0 = env.get_wrapper_attr("obs_history")[0].clone()
    chunks0 = info["eve"]["candidates"]["chunks"][0].clone()
    _, info = env.reset(options={"env_idx": [1]})
    assert torch.equal(env.get_wrapper_attr("obs_history")[0], hist0)
    assert torch.equal(info["eve"]["candidates"]["chunks"][0], chunks0)
    stac = info["eve"]["stac"]
    # no env step separates the reset rows' candidates from the previous set: nothing is scored, and the
    # freshly reset env 1 (per-step STAC, threshold 0) cannot trigger on an undefined score
    assert stac["_score"].tolist() == [False, False]
    assert stac["triggered"].tolist() == [False, False]
    assert int(stac["num_triggers"][1]) == 0 and int(stac["num_triggers"][0]) >= 1
    env.close()


def test_batched_env_rejects_discrete_actions():
    with pytest.raises(TypeError, match="Box"):
        BatchedEnv(gym.make("CartPole-v1"))
