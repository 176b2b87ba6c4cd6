"""Tests for eve_gym.wrappers.CandidateSampling: one batched call, shapes, replay, partial reset, order."""

from __future__ import annotations

import pytest
import torch

from eve_gym.testing import FakeChunkEnv, ScriptedPolicy
from eve_gym.wrappers import CandidateSampling, ChunkExecution, nominal_chunk
from tests.helpers import fake_stack


class SpyPolicy(ScriptedPolicy):
    """ScriptedPolicy that records every `sample` call: (batch size, num_samples, generator)."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.calls: list[tuple[int, int]] = []
        self.histories: list[torch.Tensor] = []

    def sample(self, obs_history, num_samples, *, generator=None, noise=None):
        self.calls.append((obs_history.shape[0], num_samples))
        self.histories.append(obs_history.clone())
        return super().sample(obs_history, num_samples, generator=generator, noise=noise)


def make(num_envs: int = 2, k: int = 6, policy=None, seed: int = 0, n_obs_steps: int = 1, batched_rows=False):
    policy = policy or SpyPolicy(chunk_size=4, n_action_steps=2, n_obs_steps=n_obs_steps)
    env = fake_stack(policy, chunk_size=4, n_action_steps=2, num_candidates=k, num_envs=num_envs,
                     n_obs_steps=n_obs_steps, seed=seed, batched_rows=batched_rows)
    return env, policy


def test_candidate_sampling_makes_one_batched_call_per_replan_with_batched_rows():
    env, spy = make(num_envs=3, k=7, batched_rows=True)
    _, info = env.reset(seed=0)
    assert spy.calls == [(3, 7)]
    for i in range(3):
        _, _, _, _, info = env.step(nominal_chunk(info))
        assert spy.calls == [(3, 7)] * (i + 2)  # one call of all B envs and all K candidates, no loop


def test_candidate_sampling_draws_each_row_from_its_own_episode_stream():
    """B rows seeded s, s+1, ... give each row the chunks it gets alone at B = 1 with that seed,
    one policy call per row by default, the same noise in one call with ``batched_rows``."""
    env, spy = make(num_envs=3, k=5)
    _, info = env.reset(seed=10)  # one int: rows 10, 11, 12
    assert spy.calls == [(1, 5)] * 3
    batched, _ = make(num_envs=3, k=5, batched_rows=True)
    _, info_b = batched.reset(seed=10)

    def noise(inf, e):  # ScriptedPolicy: chunk = clip(-obs) + spread * noise; the fake env's obs differ by B
        obs = inf["eve"]["chunk"]["obs_history"][:, -1]
        return inf["eve"]["candidates"]["chunks"] - (-obs).clamp(-1, 1)[:, None, None, :]

    rows, rows_b = noise(info, env), noise(info_b, batched)
    for b in range(3):
        alone, _ = make(num_envs=1, k=5)
        _, one = alone.reset(seed=10 + b)
        torch.testing.assert_close(rows[b], noise(one, alone)[0])
        torch.testing.assert_close(rows_b[b], noise(one, alone)[0])
    assert not torch.allclose(rows[0], rows[1])  # not one stream shared by the rows


def test_candidate_sampling_conditions_on_the_obs_history():
    env, spy = make(num_envs=2, n_obs_steps=2)
    env.reset(seed=0)
    torch.testing.assert_close(torch.cat(spy.histories[-2:]), env.get_wrapper_attr("obs_history"), rtol=0, atol=0)
    env.step(torch.zeros(2, 4, 2))
    assert torch.cat(spy.histories[-2:]).shape == (2, 2, 2)  # one call per row
    torch.testing.assert_close(torch.cat(spy.histories[-2:]), env.get_wrapper_attr("obs_history"), rtol=0, atol=0)


def test_candidate_sampling_shapes_dtype_and_nominal():
    env, _ = make(num_envs=2, k=5)
    _, info = env.reset(seed=0)
    for _ in range(2):
        cand = info["eve"]["candidates"]
        assert cand["chunks"].shape == (2, 5, 4, 2) and cand["chunks"].dtype == torch.float32
        assert cand["nominal"].tolist() == [0, 0] and cand["nominal"].dtype == torch.long
        torch.testing.assert_close(nominal_chunk(info), cand["chunks"][:, 0], rtol=0, atol=0)
        assert "sample_s" in info["eve"]["timing"]
        _, _, _, _, info = env.step(nominal_chunk(info))


def test_candidate_sampling_casts_the_policy_output_to_float32():
    class DoublePolicy(ScriptedPolicy):
        def sample(self, obs_history, num_samples, *, generator=None, noise=None):
            return super().sample(obs_history, num_samples, generator=generator).double()

    env, _ = make(policy=DoublePolicy(chunk_size=4, n_action_steps=2))
    _, info = env.reset(seed=0)
    assert info["eve"]["candidates"]["chunks"].dtype == torch.float32


def run_episode(env, seed: int, steps: int = 3) -> list[torch.Tensor]:
    _, info = env.reset(seed=seed)
    out = [info["eve"]["candidates"]["chunks"].clone()]
    for _ in range(steps):
        _, _, _, _, info = env.step(nominal_chunk(info))
        out.append(info["eve"]["candidates"]["chunks"].clone())
    return out


def test_candidate_sampling_seeded_reset_replays_candidates_exactly():
    env, _ = make()
    first = run_episode(env, seed=3)
    run_episode(env, seed=11)  # consumes the generator in between
    again = run_episode(env, seed=3)
    for a, b in zip(first, again):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    other, _ = make(seed=99)  # the construction seed does not matter once reset(seed=...) is given
    for a, b in zip(first, run_episode(other, seed=3)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_candidate_sampling_different_seeds_draw_different_candidates():
    env, _ = make()
    a, b = run_episode(env, seed=0, steps=0), run_episode(env, seed=1, steps=0)
    assert not torch.allclose(a[0], b[0])


def test_candidate_sampling_partial_reset_resamples_only_the_reset_rows():
    env, spy = make(num_envs=2, k=4)
    _, info = env.reset(seed=0)
    _, _, _, _, info = env.step(nominal_chunk(info))
    before = info["eve"]["candidates"]["chunks"].clone()
    _, info = env.reset(options={"env_idx": [1]})
    after = info["eve"]["candidates"]["chunks"]
    torch.testing.assert_close(after[0], before[0], rtol=0, atol=0)  # env 0 keeps what it acts on
    assert not torch.allclose(after[1], before[1])
    assert spy.calls[-1] == (1, 4)  # still one batched call, over the reset rows
    torch.testing.assert_close(spy.histories[-1], env.get_wrapper_attr("obs_history")[[1]], rtol=0, atol=0)


def test_candidate_sampling_without_chunk_execution_fails_at_construction():
    with pytest.raises(TypeError, match="CandidateSampling must wrap a stack that contains ChunkExecution"):
        CandidateSampling(FakeChunkEnv(), ScriptedPolicy(), num_candidates=4)


@pytest.mark.parametrize("k", [0, -3])
def test_candidate_sampling_rejects_bad_num_candidates(k):
    inner = ChunkExecution(FakeChunkEnv(), chunk_size=4, n_action_steps=2)
    with pytest.raises(ValueError, match=f"`num_candidates` must be >= 1, got {k}"):
        CandidateSampling(inner, ScriptedPolicy(chunk_size=4, n_action_steps=2), num_candidates=k)


def test_candidate_sampling_rejects_a_policy_without_sample():
    inner = ChunkExecution(FakeChunkEnv(), chunk_size=4, n_action_steps=2)
    with pytest.raises(TypeError, match="`policy` must implement ChunkPolicy.sample, got object"):
        CandidateSampling(inner, object(), num_candidates=4)
