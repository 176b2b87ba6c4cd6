"""Tests for eve_gym.ops.triggers: the trigger rules."""

from __future__ import annotations

import pytest
import torch

from eve_gym.ops.triggers import (
    any_of,
    budget_trigger,
    chunk_dispersion,
    cumulative_trigger,
    first_n_trigger,
    fixed_rate_trigger,
    per_step_trigger,
    progress_stalled,
    random_trigger,
    refractory,
)

NAN = float("nan")


def test_cumulative_trigger_uses_greater_or_equal():
    cum = torch.tensor([0.49, 0.5, 0.51, NAN])
    assert cumulative_trigger(cum, 0.5).tolist() == [False, True, True, False]


def test_cumulative_trigger_per_env_threshold():
    cum = torch.tensor([0.3, 0.3])
    assert cumulative_trigger(cum, torch.tensor([0.2, 0.4])).tolist() == [True, False]


def test_cumulative_trigger_over_a_cumsum_stays_on():
    scores = torch.tensor([[0.1, 0.2, 0.0, 0.3], [0.0, 0.0, 0.1, 0.0]])
    fired = cumulative_trigger(scores.cumsum(dim=1), 0.3)
    assert fired.tolist() == [[False, True, True, True], [False, False, False, False]]


def test_per_step_trigger_and_nan():
    score = torch.tensor([0.2, 0.5, NAN, 0.9])
    assert per_step_trigger(score, 0.5).tolist() == [False, True, False, True]
    assert per_step_trigger(score, 0.5).dtype == torch.bool


def test_progress_stalled_endpoint_difference():
    history = torch.tensor(
        [
            [-1.0, -0.8, -0.6, -0.4],  # +0.4 over 2 replans
            [-1.0, -0.9, -0.9, -0.88],  # +0.02 over 2 replans
            [-1.0, -0.5, -0.6, -0.7],  # went backwards
            [NAN, NAN, -0.5, -0.5],  # too short a history for window 2
        ]
    )
    assert progress_stalled(history, window=2, min_delta=0.05).tolist() == [
        False,
        True,
        True,
        False,
    ]
    assert progress_stalled(history, window=1, min_delta=0.05).tolist() == [False, True, True, True]


def test_progress_stalled_short_history_never_fires():
    history = torch.zeros(3, 2)
    assert progress_stalled(history, window=2, min_delta=1.0).tolist() == [False] * 3


@pytest.mark.parametrize(("window", "shape"), [(0, (2, 4)), (-1, (2, 4)), (2, (4,))])
def test_progress_stalled_bad_inputs_raise(window, shape):
    with pytest.raises(ValueError, match="window|progress_history"):
        progress_stalled(torch.zeros(shape), window=window, min_delta=0.1)


def test_fixed_rate_trigger_period_and_offset():
    idx = torch.arange(9)
    assert torch.nonzero(fixed_rate_trigger(idx, 4)).flatten().tolist() == [0, 4, 8]
    assert torch.nonzero(fixed_rate_trigger(idx, 4, offset=2)).flatten().tolist() == [2, 6]
    assert fixed_rate_trigger(idx, 1).all()


@pytest.mark.parametrize(("every", "offset"), [(0, 0), (-2, 0), (2, -1), (1.5, 0)])
def test_fixed_rate_trigger_bad_inputs_raise(every, offset):
    with pytest.raises(ValueError, match="every|offset"):
        fixed_rate_trigger(torch.arange(3), every, offset=offset)


def test_any_of_combines_masks():
    a = torch.tensor([True, False, False, False])
    b = torch.tensor([False, False, True, False])
    c = torch.tensor([False, True, False, False])
    assert any_of(a).tolist() == a.tolist()
    assert any_of(a, b, c).tolist() == [True, True, True, False]
    with pytest.raises(ValueError, match="at least one"):
        any_of()


# ---------------------------------------------------------------- when-to-ask triggers (issue 13)


def test_first_n_trigger_fires_on_the_first_n_replans_only():
    assert first_n_trigger(torch.arange(6), 3).tolist() == [True, True, True, False, False, False]
    assert not first_n_trigger(torch.arange(4), 0).any()
    assert first_n_trigger(torch.tensor([7, 1]), 2).tolist() == [False, True]  # per env


@pytest.mark.parametrize("n", [-1, 1.5, True])
def test_first_n_trigger_bad_n_raises(n):
    with pytest.raises(ValueError, match="`n` must be an int >= 0"):
        first_n_trigger(torch.arange(3), n)


def test_random_trigger_replays_from_the_seed_and_nests_across_p():
    draws = {p: torch.stack([random_trigger(p, 3, g) for _ in range(400)]) for p in (0.2, 0.5, 0.8)
             for g in [torch.Generator().manual_seed(11)]}
    again = torch.stack([random_trigger(0.5, 3, g) for g in [torch.Generator().manual_seed(11)] for _ in range(400)])
    assert torch.equal(draws[0.5], again)
    other = torch.stack([random_trigger(0.5, 3, g) for g in [torch.Generator().manual_seed(12)] for _ in range(400)])
    assert not torch.equal(draws[0.5], other)
    # same uniforms, so a replan that fires at p = 0.2 fires at 0.5 and at 0.8
    assert bool((draws[0.2] <= draws[0.5]).all() and (draws[0.5] <= draws[0.8]).all())
    for p, d in draws.items():  # 1200 Bernoulli draws: 4 standard errors is < 0.05
        assert abs(d.float().mean().item() - p) < 0.05, (p, d.float().mean().item())


def test_random_trigger_extremes_and_bad_p():
    assert random_trigger(1.0, 5).all() and not random_trigger(0.0, 5).any()
    with pytest.raises(ValueError, match=r"`p` must be in \[0, 1\], got 1.5"):
        random_trigger(1.5, 2)


def test_budget_trigger_fires_on_running_records_until_the_budget_is_spent():
    scores = torch.tensor([0.3, 0.1, 0.5, 0.4, 0.9, 1.0])
    used, fired = torch.zeros(1, dtype=torch.long), []
    for t in range(len(scores)):
        f = budget_trigger(scores[t:t + 1], scores[None, :t + 1], used, budget=3, quantile=1.0)
        used += f.long()
        fired.append(bool(f[0]))
    # records at 0.3, 0.5, 0.9; 1.0 is a record too but the budget of 3 is spent
    assert fired == [True, False, True, False, True, False]


def test_budget_trigger_quantile_nan_and_per_env_budget():
    hist = torch.tensor([[NAN, 0.2, 0.4, 0.3], [NAN, NAN, NAN, NAN], [NAN, 0.2, 0.4, 0.3]])
    used = torch.tensor([0, 0, 5])
    # the 0.5-quantile of (0.2, 0.4, 0.3) is 0.3: a current 0.3 ties and fires; NaN never fires
    assert budget_trigger(hist[:, -1], hist, used, budget=5, quantile=0.5).tolist() == [True, False, False]
    assert budget_trigger(hist[:, -1], hist, used, budget=5, quantile=1.0).tolist() == [False, False, False]
    assert budget_trigger(torch.tensor([1.0]), torch.zeros(1, 0), torch.tensor([0]), budget=2).tolist() == [False]


@pytest.mark.parametrize(("kwargs", "match"), [({"budget": -1}, "`budget` must be an int >= 0"),
                                               ({"budget": 2, "quantile": 1.5}, "`quantile` must be in"),
                                               ({"budget": 2, "history": torch.zeros(3)}, "`history` must be")])
def test_budget_trigger_bad_inputs_raise(kwargs, match):
    kw = {"score": torch.zeros(1), "history": torch.zeros(1, 2), "used": torch.zeros(1, dtype=torch.long), **kwargs}
    with pytest.raises(ValueError, match=match):
        budget_trigger(**kw)


def test_chunk_dispersion_is_half_the_mean_pairwise_squared_distance():
    g = torch.Generator().manual_seed(0)
    chunks = torch.randn(3, 6, 5, 4, generator=g)
    rows, dims = slice(1, 3), [0, 2, 3]
    got = chunk_dispersion(chunks, rows=rows, action_dims=dims)
    x = chunks[:, :, rows][..., dims].reshape(3, 6, -1).double()
    d2 = (x[:, :, None] - x[:, None]).pow(2).sum(-1)  # (B, K, K), zero diagonal
    expected = d2.sum((1, 2)) / (6 * 5) / 2
    torch.testing.assert_close(got, expected.float(), rtol=1e-5, atol=1e-6)
    # the excluded rows and dims do not matter; identical candidates have no spread
    moved = chunks.clone()
    moved[:, :, 4] += 100.0
    moved[..., 1] += 100.0
    torch.testing.assert_close(chunk_dispersion(moved, rows=rows, action_dims=dims), got)
    assert chunk_dispersion(chunks[:, :1].expand(3, 6, 5, 4)).abs().max().item() < 1e-12


def test_chunk_dispersion_one_candidate_is_nan_and_bad_shape_raises():
    assert torch.isnan(chunk_dispersion(torch.zeros(2, 1, 3, 2))).all()
    with pytest.raises(ValueError, match=r"`chunks` must be \(B, K, H, A\)"):
        chunk_dispersion(torch.zeros(2, 3, 2))


def test_refractory_drops_alarms_within_the_gap_of_the_last_kept_one():
    replan = torch.tensor([4, 4, 4, 4])
    last = torch.tensor([3, 2, 1, -(10**9)])
    fired = torch.tensor([True, True, True, False])
    assert refractory(fired, replan, last, 2).tolist() == [False, False, True, False]
    assert refractory(fired, replan, last, 0).tolist() == [True, True, True, False]  # 0 keeps every alarm


def test_refractory_bad_gap_raises():
    with pytest.raises(ValueError, match="`min_gap` must be >= 0, got -1"):
        refractory(torch.tensor([True]), torch.tensor([0]), torch.tensor([0]), -1)
