"""Tests for eve_gym.wrappers.STACMonitor: scores, trigger modes, counters, partial reset, stack order."""

from __future__ import annotations

import math

import pytest
import torch

from eve_gym.ops.mmd import stac_score
from eve_gym.ops.triggers import budget_trigger, chunk_dispersion
from eve_gym.testing import FakeChunkEnv, ScriptedPolicy
from eve_gym.wrappers import CandidateSampling, ChunkExecution, STACMonitor, nominal_chunk
from tests.helpers import fake_stack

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
    kw.setdefault("threshold", 0.5)
    return fake_stack(policy, chunk_size=H, n_action_steps=N_ACT, num_candidates=k, num_envs=num_envs, monitor=kw)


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
        ({"random_p": 1.2}, r"`random_p` must be in \[0, 1\], got 1.2"),
        ({"first_n": -1}, "`first_n` must be an int >= 0, got -1"),
        ({"budget": 2.5}, "`budget` must be an int >= 0, got 2.5"),
        ({"budget_quantile": -0.1}, "`budget_quantile` must be in"),
        ({"budget_score": "mmd"}, "`budget_score` must be one of"),
        ({"triggers": ("dispersion",)}, "the 'dispersion' trigger needs `dispersion_threshold`"),
    ],
)
def test_stac_monitor_rejects_bad_arguments(kwargs, match):
    env = CandidateSampling(ChunkExecution(FakeChunkEnv(), chunk_size=H, n_action_steps=N_ACT),
                            ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT), num_candidates=K)
    kwargs = {"threshold": 0.5, **kwargs}
    with pytest.raises(ValueError, match=match):
        STACMonitor(env, n_action_steps=N_ACT, **kwargs)


# ---------------------------------------------------------------- when-to-ask triggers (issue 13)


def fired(infos) -> list[bool]:
    return [bool(stac(i)["triggered"][0]) for i in infos]


def test_stac_monitor_random_trigger_replays_from_the_episode_seed():
    env = make(triggers=("random",), random_p=0.5)
    first = fired(rollout(env, 30, seed=3))
    rollout(env, 30, seed=4)  # another episode in between: nothing carries over into the next one
    assert fired(rollout(env, 30, seed=3)) == first
    assert fired(rollout(make(triggers=("random",), random_p=0.5), 30, seed=3)) == first  # a fresh worker
    assert fired(rollout(env, 30, seed=5)) != first
    assert 5 < sum(first) < 26  # 31 Bernoulli(0.5) draws


def test_stac_monitor_random_trigger_nests_across_p_and_ignores_other_triggers():
    lo = fired(rollout(make(triggers=("random",), random_p=0.3), 40, seed=7))
    hi = fired(rollout(make(triggers=("random",), random_p=0.7), 40, seed=7))
    assert all(h for lo_, h in zip(lo, hi) if lo_) and sum(hi) > sum(lo)
    # the schedule is a function of (seed, replan) only, whatever else is composed with it
    composed = fired(rollout(make(triggers=("random", "never"), random_p=0.3), 40, seed=7))
    assert composed == lo
    # its stream is not the candidate sampler's (which is seeded with the episode seed itself)
    for seed in range(3):
        sampler_stream = [bool(torch.rand(1, generator=g)[0] < 0.5) for g in [torch.Generator().manual_seed(seed)]
                          for _ in range(41)]
        assert fired(rollout(make(triggers=("random",), random_p=0.5), 40, seed=seed)) != sampler_stream
    # it can fire at the reset (replan 0)
    firsts = [fired(rollout(make(triggers=("random",), random_p=0.5), 0, seed=s))[0] for s in range(20)]
    assert 0 < sum(firsts) < 20


def test_stac_monitor_first_n_trigger_fires_at_the_first_n_replans():
    env = make(triggers=("first_n",), first_n=3)
    assert fired(rollout(env, 5)) == [True, True, True, False, False, False]
    assert fired(rollout(env, 5, seed=1)) == [True, True, True, False, False, False]  # reset restarts it
    assert stac(rollout(env, 5)[-1])["num_triggers"].tolist() == [3]


def test_stac_monitor_budget_trigger_spends_at_most_m_calls_on_high_scores():
    infos = rollout(make(triggers=("budget",), budget=2, budget_quantile=0.5), 12)
    scores = torch.tensor([float(stac(i)["score"][0]) for i in infos])
    # the same rule replayed on the recorded scores (the reset has no STAC score and never fires)
    used, expected = torch.zeros(1, dtype=torch.long), []
    for t in range(len(scores)):
        f = budget_trigger(scores[t:t + 1], scores[None, :t + 1], used, budget=2, quantile=0.5)
        used += f.long()
        expected.append(bool(f[0]))
    assert fired(infos) == expected and sum(expected) == 2 and not expected[0]
    assert stac(infos[-1])["num_triggers"].tolist() == [2]
    # quantile 0 fires at every scored replan until the M calls are spent; a reset refills the budget
    env = make(triggers=("budget",), budget=5, budget_quantile=0.0)
    for seed in (0, 1):
        assert fired(rollout(env, 12, seed=seed)) == [False] + [True] * 5 + [False] * 7


def test_stac_monitor_budget_trigger_on_dispersion_can_fire_at_the_reset():
    infos = rollout(make(triggers=("budget",), budget=1, budget_score="dispersion"), 4)
    assert fired(infos) == [True, False, False, False, False]  # the first score is its own maximum


def test_stac_monitor_records_the_dispersion_of_the_executed_rows():
    # the executed rows are [action_offset, action_offset + n_action_steps), read from ChunkExecution
    inner = ChunkExecution(FakeChunkEnv(num_envs=2), chunk_size=H, n_action_steps=N_ACT, action_offset=1)
    env = STACMonitor(CandidateSampling(inner, ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT), num_candidates=K),
                      threshold=0.5, n_action_steps=N_ACT, action_dims=[1])
    assert env.action_offset == 1
    for info in rollout(env, 3):
        chunks = info["eve"]["candidates"]["chunks"]
        expected = chunk_dispersion(chunks, rows=slice(1, 1 + N_ACT), action_dims=[1])
        torch.testing.assert_close(stac(info)["dispersion"], expected)
        assert not torch.allclose(expected, chunk_dispersion(chunks, rows=slice(0, N_ACT), action_dims=[1]))
        assert stac(info)["dispersion"].shape == (2,)


def test_stac_monitor_dispersion_trigger_fires_on_a_spread_policy_only():
    # spread 0.1: dispersion ~ N_ACT * A * 0.01 = 0.04; spread 1.0: ~ 4
    wide = rollout(make(policy=ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT, spread=1.0),
                        triggers=("dispersion",), dispersion_threshold=0.5), 4)
    tight = rollout(make(triggers=("dispersion",), dispersion_threshold=0.5), 4)
    assert fired(wide) == [True] * 5  # including the reset: no wait for a second replan
    assert fired(tight) == [False] * 5
    assert max(float(stac(i)["dispersion"][0]) for i in tight) < 0.5 < min(
        float(stac(i)["dispersion"][0]) for i in wide)


def test_stac_monitor_dispersion_trigger_needs_two_candidates():
    with pytest.raises(ValueError, match="needs `num_candidates` >= 2, got 1"):
        make(k=1, triggers=("dispersion",), dispersion_threshold=0.1)


def test_stac_monitor_budget_partial_reset_refills_only_the_reset_env():
    env = make(num_envs=2, triggers=("budget",), budget=1, budget_score="dispersion")
    infos = rollout(env, 2)
    assert [stac(i)["triggered"].tolist() for i in infos] == [[True, True], [False, False], [False, False]]
    _, info = env.reset(options={"env_idx": [1]})
    assert stac(info)["triggered"].tolist() == [False, True]
    _, _, _, _, info = env.step(nominal_chunk(info))
    assert stac(info)["triggered"].tolist() == [False, False]


def test_stac_monitor_min_gap_keeps_one_alarm_per_gap_whatever_the_detectors():
    env = make(triggers=("always",), min_gap=2)
    assert fired(rollout(env, 7)) == [True, False, False, True, False, False, True, False]
    assert fired(rollout(env, 3, seed=1)) == [True, False, False, True]  # a reset forgets the last alarm
    assert fired(rollout(make(triggers=("always",), min_gap=0), 2)) == [True, True, True]


class GraspAfter:
    """event_fn: the key event holds from the n-th call on (per env)."""

    def __init__(self, n: list[int]) -> None:
        self.n, self.calls = torch.tensor(n), 0

    def __call__(self, env) -> torch.Tensor:
        out = self.calls >= self.n
        self.calls += 1
        return out


def test_stac_monitor_event_trigger_asks_until_the_key_event_holds():
    env = make(num_envs=2, triggers=("event",), event_fn=GraspAfter([2, 4]))
    infos = rollout(env, 5)
    per_env = [[bool(stac(i)["triggered"][b]) for i in infos] for b in range(2)]
    assert per_env == [[True, True, False, False, False, False], [True, True, True, True, False, False]]
    with_gap = make(triggers=("event",), event_fn=GraspAfter([4]), min_gap=1)
    assert fired(rollout(with_gap, 5)) == [True, False, True, False, False, False]


def test_stac_monitor_event_trigger_needs_an_event_fn_and_min_gap_an_int():
    with pytest.raises(ValueError, match="the 'event' trigger needs `event_fn"):
        make(triggers=("event",))
    with pytest.raises(ValueError, match="`min_gap` must be an int >= 0, got -1"):
        make(min_gap=-1)


# ---------------------------------------------------------------- the "fiper" trigger (issue 37)
class SpreadPolicy(ScriptedPolicy):
    """ScriptedPolicy whose spread per env row is set by the test (a row's candidates spread wider = higher ACE)."""

    def __init__(self, spreads, **kw) -> None:
        super().__init__(**kw)
        self.spreads = torch.as_tensor(spreads, dtype=torch.float32)

    def sample(self, obs_history, num_samples, *, generator=None, noise=None):
        b, m = obs_history.shape[0], self.metadata
        if noise is None:
            noise = torch.randn((b, num_samples, m.chunk_size, m.action_dim), generator=generator)
        return self._mean(obs_history)[:, None, None, :] + self.spreads[:b, None, None, None] * noise


def make_fiper(spreads, **kw) -> STACMonitor:
    """A B = len(spreads) stack whose rows' candidates spread ``spreads`` (one batched policy call for all rows)."""
    policy = SpreadPolicy(spreads, chunk_size=H, n_action_steps=N_ACT)
    env = ChunkExecution(FakeChunkEnv(num_envs=len(spreads)), chunk_size=H, n_action_steps=N_ACT)
    env = CandidateSampling(env, policy, num_candidates=K, batched_rows=True)
    return STACMonitor(env, threshold=0.5, n_action_steps=N_ACT, **kw)


def _rnd():
    from eve_gym.ops.fiper import rnd_networks

    return rnd_networks(2, seed=0)  # FakeChunkEnv: (B, O = 1, 2) observations, embedded as (B, 2)


def _embed(scale):
    """An embedding that multiplies row i's newest observation by ``scale[i]`` (far from the origin = novel)."""
    s = torch.as_tensor(scale, dtype=torch.float32)
    return lambda hist: hist[:, -1] * s[: hist.shape[0], None]


def test_stac_monitor_fiper_alarm_is_the_pure_rule_on_the_episode_histories():
    from eve_gym.ops.fiper import fiper_alarm, rnd_score

    target, predictor = _rnd()
    embed = _embed([1.0, 1.0])
    env = make_fiper([0.01, 0.5], triggers=("never",), rnd=(target, predictor), embed_fn=embed)
    infos = rollout(env, 6)
    ace = torch.stack([stac(i)["ace"] for i in infos], 1)
    nov = torch.stack([stac(i)["novelty"] for i in infos], 1)
    assert torch.isfinite(ace).all() and torch.isfinite(nov).all()
    assert bool((ace[1] > ace[0] + 5).all())  # 50x the spread: d log 50 nats more (d = 4)
    torch.testing.assert_close(nov[:, 0], rnd_score(target, predictor, embed(infos[0]["eve"]["chunk"]["obs_history"])))
    # thresholds between the observed values: the trigger fires exactly where the pure rule does
    thr = (float(ace.median()), float(nov.median()))
    env = make_fiper([0.01, 0.5], triggers=("fiper",), rnd=(target, predictor), embed_fn=embed,
                     fiper_thresholds=thr, fiper_window=2)
    infos = rollout(env, 6)
    fired = torch.stack([stac(i)["triggered"] for i in infos], 1)
    for t in range(len(infos)):
        assert fired[:, t].tolist() == fiper_alarm(ace[:, : t + 1], nov[:, : t + 1], *thr, window=2).tolist(), t
    assert fired[1].any() and not fired[0].any()  # only the wide row passes the entropy threshold


def test_stac_monitor_fiper_needs_both_scores_and_keeps_rows_independent():
    target, predictor = _rnd()
    # row 0: narrow candidates, novel observations; row 1: wide candidates, familiar ones
    kw = {"rnd": (target, predictor), "embed_fn": _embed([1000.0, 0.0])}
    infos = rollout(make_fiper([0.01, 0.5], triggers=("never",), **kw), 3)
    ace = torch.stack([stac(i)["ace"] for i in infos], 1)
    nov = torch.stack([stac(i)["novelty"] for i in infos], 1)
    mid_ace, mid_nov = float((ace[0].max() + ace[1].min()) / 2), float((nov[1].max() + nov[0].min()) / 2)
    assert ace[1].min() > ace[0].max() and nov[0].min() > nov[1].max()
    cases = {(mid_ace, mid_nov): [False, False],  # each row passes one score only
             (float(ace.min()) - 1, mid_nov): [True, False],  # entropy passes everywhere: novelty decides
             (mid_ace, -1.0): [False, True]}  # novelty passes everywhere: entropy decides
    for thr, expected in cases.items():
        infos = rollout(make_fiper([0.01, 0.5], triggers=("fiper",), fiper_thresholds=thr, **kw), 3)
        assert all(stac(i)["triggered"].tolist() == expected for i in infos), (thr, expected)


def test_stac_monitor_fiper_partial_reset_blanks_only_the_reset_rows():
    target, predictor = _rnd()
    env = make_fiper([0.5, 0.5], triggers=("fiper",), rnd=(target, predictor), embed_fn=_embed([1.0, 1.0]),
               fiper_thresholds=(-1e9, -1.0), fiper_window=3)
    rollout(env, 3)
    before = torch.stack(env.ace_history, 1).clone()
    assert before.shape == (2, 4) and torch.isfinite(before).all()
    _, info = env.reset(options={"env_idx": [1]})
    after = torch.stack(env.ace_history, 1)
    assert after.shape == (2, 4)  # no new replan for row 0
    torch.testing.assert_close(after[0], before[0])
    assert torch.isnan(after[1, :3]).all() and after[1, 3] == stac(info)["ace"][1]
    assert torch.isnan(torch.stack(env.novelty_history, 1)[1, :3]).all()
    assert stac(info)["triggered"].tolist() == [False, True]  # row 0 was decided at its last step
    _, _, _, _, info = env.step(nominal_chunk(info))
    assert stac(info)["triggered"].tolist() == [True, True]


def test_stac_monitor_fiper_without_its_calibration_fails_at_build_time():
    target, predictor = _rnd()
    with pytest.raises(ValueError, match="'fiper' trigger needs `fiper_thresholds`.*eve-calibrate .*--fiper"):
        make(triggers=("fiper",), rnd=(target, predictor), embed_fn=_embed([1.0]))
    with pytest.raises(ValueError, match="'fiper' trigger needs `rnd`"):
        make(triggers=("fiper",), fiper_thresholds=(1.0, 1.0))
    with pytest.raises(ValueError, match="give both or neither"):
        make(rnd=(target, predictor))
    with pytest.raises(ValueError, match="'fiper' trigger needs `num_candidates` >= 2"):
        make(k=1, triggers=("fiper",), fiper_thresholds=(1.0, 1.0), rnd=(target, predictor),
             embed_fn=_embed([1.0]))
    infos = rollout(make(), 1)  # no RND pair: ACE still scored, novelty NaN
    assert torch.isfinite(stac(infos[-1])["ace"]).all() and torch.isnan(stac(infos[-1])["novelty"]).all()
