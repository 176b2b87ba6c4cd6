"""Tests for eve_gym.wrappers.STACMonitor: scores, trigger modes, counters, partial reset, stack order."""

from __future__ import annotations

import math

import pytest
import torch

from eve_gym.ops.mmd import stac_score
from eve_gym.testing import FakeChunkEnv, ScriptedPolicy
from eve_gym.wrappers import CandidateSampling, ChunkExecution, STACMonitor, nominal_chunk

H, N_ACT, K = 4, 2, 8




class ErraticPolicy(ScriptedPolicy):
    """Each call draws its K candidates around a mean far from the previous call's (+-1 alternating)."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.sign = 1.0

    def sample(self, obs_history, num_samples, *, generator=None, noise=None):
        b, m = obs_history.shape[0], self.metadata
        noise = torch.randn((b, num_samples, m.chunk_size, m.action_dim), generator=generator)
        self.sign = -self.sign
        return self.sign * torch.ones(b, 1, 1, m.action_dim) + self.spread * noise


def make(policy=None, num_envs: int = 1, k: int = K, **kw) -> STACMonitor:
    policy = policy or ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT)
    env = ChunkExecution(FakeChunkEnv(num_envs=num_envs), chunk_size=H, n_action_steps=N_ACT)
    env = CandidateSampling(env, policy, num_candidates=k)
    kw.setdefault("threshold", 0.5)
    return STACMonitor(env, n_action_steps=N_ACT, **kw)


def rollout(env, replans: int, seed: int = 0) -> list[dict]:
    """The info of the reset and of each step, executing the nominal chunk."""
    _, info = env.reset(seed=seed)
    infos = [info]
    for _ in range(replans):
        _, _, _, _, info = env.step(nominal_chunk(info))
        infos.append(info)
    return infos


def stac(info: dict) -> dict:
    return info["eve"]["stac"]


def test_stac_monitor_first_replan_has_no_score():
    infos = rollout(make(num_envs=2), 2)
    first = stac(infos[0])
    assert first["_score"].tolist() == [False, False] and torch.isnan(first["score"]).all()
    assert first["cumulative"].tolist() == [0.0, 0.0] and torch.isnan(first["max_score"]).all()
    for info in infos[1:]:
        assert stac(info)["_score"].tolist() == [True, True]
        assert torch.isfinite(stac(info)["score"]).all() and (stac(info)["score"] >= 0).all()


def test_stac_monitor_score_equals_ops_stac_score_on_the_same_candidates():
    infos = rollout(make(num_envs=2), 3)
    for prev, curr in zip(infos, infos[1:]):
        expected = stac_score(prev["eve"]["candidates"]["chunks"], curr["eve"]["candidates"]["chunks"], N_ACT)
        torch.testing.assert_close(stac(curr)["score"], expected.float(), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize(("gamma", "action_dims"), [("median", None), (0.7, [1]), (None, [0])])
def test_stac_monitor_passes_gamma_and_action_dims_to_the_score(gamma, action_dims):
    infos = rollout(make(policy=ErraticPolicy(chunk_size=H, n_action_steps=N_ACT), gamma=gamma,
                         action_dims=action_dims), 2)
    for prev, curr in zip(infos, infos[1:]):
        expected = stac_score(prev["eve"]["candidates"]["chunks"], curr["eve"]["candidates"]["chunks"], N_ACT,
                              gamma=gamma, action_dims=action_dims)
        torch.testing.assert_close(stac(curr)["score"], expected.float(), rtol=1e-6, atol=1e-7)


def test_stac_monitor_fires_on_an_erratic_policy_and_stays_quiet_on_a_consistent_one():
    erratic = rollout(make(policy=ErraticPolicy(chunk_size=H, n_action_steps=N_ACT), mode="per_step"), 4)
    consistent = rollout(make(mode="per_step"), 4)
    assert [bool(stac(i)["triggered"][0]) for i in erratic] == [False, True, True, True, True]
    assert [bool(stac(i)["triggered"][0]) for i in consistent] == [False] * 5
    assert min(float(stac(i)["score"][0]) for i in erratic[1:]) > 10 * max(
        float(stac(i)["score"][0]) for i in consistent[1:])


def test_stac_monitor_cumulative_mode_sums_scores_and_per_step_mode_does_not():
    scores = [float(stac(i)["score"][0]) for i in rollout(make(triggers=("never",)), 4)[1:]]
    threshold = 0.5 * (max(scores) + sum(scores))  # above every single score, below their sum
    assert max(scores) < threshold < sum(scores)
    cum = rollout(make(threshold=threshold, mode="cumulative"), 4)
    per = rollout(make(threshold=threshold, mode="per_step"), 4)
    running = torch.tensor(scores).cumsum(0)
    torch.testing.assert_close(torch.stack([stac(i)["cumulative"][0] for i in cum[1:]]), running,
                               rtol=1e-6, atol=1e-7)
    fired = [bool(stac(i)["triggered"][0]) for i in cum[1:]]
    assert fired == (running >= threshold).tolist() and fired[-1] and not fired[0]
    assert fired == sorted(fired)  # once past the threshold, every later replan alarms
    assert not any(bool(stac(i)["triggered"][0]) for i in per)
    assert math.isclose(float(stac(cum[-1])["max_score"][0]), max(scores), rel_tol=1e-6)


def test_stac_monitor_always_and_never_triggers():
    always = rollout(make(triggers=("always",)), 3)
    never = rollout(make(policy=ErraticPolicy(chunk_size=H, n_action_steps=N_ACT), threshold=0.0,
                         triggers=("never",)), 3)
    assert [bool(stac(i)["triggered"][0]) for i in always] == [True] * 4
    assert [bool(stac(i)["triggered"][0]) for i in never] == [False] * 4
    assert stac(never[-1])["num_triggers"].tolist() == [0]
    assert all(bool(stac(i)["_score"][0]) for i in never[1:])  # scores are recorded whatever the triggers


@pytest.mark.parametrize(("every", "expected"), [(1, [False, True, True, True, True, True]),
                                                 (2, [False, False, True, False, True, False]),
                                                 (3, [False, False, False, True, False, False])])
def test_stac_monitor_fixed_rate_trigger_fires_every_k_replans(every, expected):
    infos = rollout(make(triggers=("fixed_rate",), every=every), 5)
    assert [bool(stac(i)["triggered"][0]) for i in infos] == expected
    assert stac(infos[-1])["num_triggers"].tolist() == [sum(expected)]


def test_stac_monitor_progress_trigger_fires_on_a_stall():
    # env 0 gains 1 per replan; env 1 never moves: a quiet stall that MMD would not flag
    progress = lambda env: torch.stack([env.t[0].float(), torch.tensor(0.0)])  # noqa: E731
    env = make(num_envs=2, triggers=("progress",), progress_fn=progress, progress_window=2)
    infos = rollout(env, 4)
    fired = [stac(i)["triggered"].tolist() for i in infos]
    assert fired == [[False, False], [False, False], [False, True], [False, True], [False, True]]


def test_stac_monitor_triggers_compose_with_any_of():
    progress = lambda env: torch.zeros(env.num_envs)  # noqa: E731
    env = make(triggers=("fixed_rate", "progress"), every=4, progress_fn=progress, progress_window=3)
    fired = [bool(stac(i)["triggered"][0]) for i in rollout(env, 5)]
    assert fired == [False, False, False, True, True, True]  # progress from replan 3, fixed rate at 4


def test_stac_monitor_num_triggers_counts_and_resets():
    env = make(triggers=("always",))
    infos = rollout(env, 3)
    assert [stac(i)["num_triggers"].tolist() for i in infos] == [[1], [2], [3], [4]]
    assert stac(infos[-1])["num_triggers"].dtype == torch.long
    _, info = env.reset(seed=1)
    assert stac(info)["num_triggers"].tolist() == [1] and stac(info)["cumulative"].tolist() == [0.0]


def test_stac_monitor_partial_reset_touches_only_the_reset_envs():
    env = make(num_envs=2, threshold=0.0, mode="cumulative")
    infos = rollout(env, 2)
    before = {k: v.clone() for k, v in stac(infos[-1]).items()}
    assert before["num_triggers"].tolist() == [2, 2]
    _, info = env.reset(options={"env_idx": [1]})
    after = stac(info)
    assert after["cumulative"][0] == before["cumulative"][0]
    assert after["max_score"][0] == before["max_score"][0]
    assert after["num_triggers"].tolist() == [2, 0]  # no replan happened for env 0
    assert after["_score"].tolist() == [False, False] and torch.isnan(after["score"]).all()
    assert after["triggered"].tolist() == [False, False]
    assert after["cumulative"][1] == 0.0 and torch.isnan(after["max_score"][1])
    # the next replan scores env 0 against the candidates it acted on, env 1 starts over
    _, _, _, _, nxt = env.step(nominal_chunk(info))
    expected = stac_score(info["eve"]["candidates"]["chunks"], nxt["eve"]["candidates"]["chunks"], N_ACT)
    assert stac(nxt)["_score"].tolist() == [True, True]
    torch.testing.assert_close(stac(nxt)["score"], expected.float(), rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(stac(nxt)["cumulative"], torch.stack(
        [before["cumulative"][0] + expected[0], expected[1]]).float(), rtol=1e-6, atol=1e-7)


def test_stac_monitor_partial_reset_keeps_the_other_envs_progress_window():
    # env 0 gains 2 per replan (4 per window of 2 > min_delta 3); a replan counted twice would stall it
    progress = lambda env: torch.stack([env.t[0].float(), torch.tensor(0.0)])  # noqa: E731
    env = make(num_envs=2, triggers=("progress",), progress_fn=progress, progress_window=2,
               progress_min_delta=3.0)
    infos = rollout(env, 2)
    assert stac(infos[-1])["triggered"].tolist() == [False, True]
    _, info = env.reset(options={"env_idx": [1]})
    assert stac(info)["triggered"].tolist() == [False, False]
    _, _, _, _, info = env.step(nominal_chunk(info))
    assert stac(info)["triggered"].tolist() == [False, False]  # env 1 needs a fresh window
    _, _, _, _, info = env.step(nominal_chunk(info))
    assert stac(info)["triggered"].tolist() == [False, True]


def test_stac_monitor_without_candidate_sampling_fails_at_construction():
    inner = ChunkExecution(FakeChunkEnv(), chunk_size=H, n_action_steps=N_ACT)
    with pytest.raises(TypeError, match="STACMonitor must wrap a stack that contains CandidateSampling"):
        STACMonitor(inner, threshold=0.5, n_action_steps=N_ACT)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"threshold": -0.1}, "`threshold` must be >= 0, got -0.1"),
        ({"mode": "sliding"}, "`mode` must be 'cumulative' or 'per_step', got 'sliding'"),
        ({"triggers": ("stac", "sometimes")}, "`triggers` must be a non-empty subset of"),
        ({"triggers": ()}, "`triggers` must be a non-empty subset of"),
        ({"triggers": ("progress",)}, "the 'progress' trigger needs `progress_fn"),
        ({"every": 0}, "`every` must be >= 1, got 0"),
    ],
)
def test_stac_monitor_rejects_bad_arguments(kwargs, match):
    env = CandidateSampling(ChunkExecution(FakeChunkEnv(), chunk_size=H, n_action_steps=N_ACT),
                            ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT), num_candidates=K)
    kwargs = {"threshold": 0.5, **kwargs}
    with pytest.raises(ValueError, match=match):
        STACMonitor(env, n_action_steps=N_ACT, **kwargs)
