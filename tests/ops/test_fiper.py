"""FIPER's scores (eve_gym.ops.fiper): the k-NN action-chunk entropy, RND novelty and the windowed two-score alarm."""

from __future__ import annotations

import math

import pytest
import torch

from eve_gym.ops.fiper import action_chunk_entropy, fiper_alarm, fit_rnd, rnd_networks, rnd_score, windowed_mean
from eve_gym.ops.triggers import chunk_dispersion


def _gauss(b, k, h, a, sigma=1.0, seed=0):
    return sigma * torch.randn(b, k, h, a, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize(("d", "sigma"), [(1, 1.0), (2, 0.5), (4, 2.0)])
def test_entropy_of_gaussian_candidates_matches_the_analytic_entropy(d, sigma):
    # H(N(0, sigma^2 I_d)) = d/2 log(2 pi e sigma^2); the k-NN estimate is consistent (Kraskov et al. 2004)
    x = _gauss(4, 2000, 1, d, sigma)
    want = d / 2 * math.log(2 * math.pi * math.e * sigma**2)
    got = action_chunk_entropy(x)
    assert got.shape == (4,) and got.dtype == torch.float32
    torch.testing.assert_close(got.mean(), torch.tensor(want), rtol=0, atol=0.06 * d)


def test_entropy_shifts_by_d_log_c_when_every_candidate_is_scaled_and_ignores_translation():
    x = _gauss(2, 40, 16, 4)
    d = 16 * 4
    h = action_chunk_entropy(x)
    torch.testing.assert_close(action_chunk_entropy(3 * x), h + d * math.log(3), rtol=0, atol=1e-3)
    torch.testing.assert_close(action_chunk_entropy(x + 7.0), h, rtol=0, atol=1e-3)


def test_entropy_respects_multimodality_where_the_covariance_trace_does_not():
    """Two tight modes far apart (a policy choosing between two ways round an obstacle) have low entropy; the
    covariance trace of chunk_dispersion scores them as the most uncertain set."""
    tight = _gauss(1, 40, 4, 2, sigma=0.01, seed=1)
    bimodal = tight.clone()
    bimodal[:, 20:] += 5.0
    broad = _gauss(1, 40, 4, 2, sigma=1.0, seed=2)
    assert chunk_dispersion(bimodal) > chunk_dispersion(broad)
    assert action_chunk_entropy(bimodal) < action_chunk_entropy(broad)
    # splitting one tight mode in two far-apart halves adds about log 2 nats (each point's neighbours thin out
    # twofold), a small fraction of what widening the mode to the broad set's spread adds (d log 100 ~ 37)
    one = _gauss(1, 40, 4, 2, sigma=0.01, seed=1)
    split = float(action_chunk_entropy(bimodal) - action_chunk_entropy(one))
    assert 0 < split < 0.05 * float(action_chunk_entropy(broad) - action_chunk_entropy(one))


def test_entropy_rows_dims_and_identical_candidates():
    x = _gauss(1, 10, 4, 3)
    torch.testing.assert_close(
        action_chunk_entropy(x, rows=slice(1, 3), action_dims=[0, 2]), action_chunk_entropy(x[:, :, 1:3][..., [0, 2]])
    )
    same = torch.zeros(1, 5, 2, 2)
    assert torch.isfinite(action_chunk_entropy(same)).all()  # floored distances, no -inf
    assert float(action_chunk_entropy(same)) < float(action_chunk_entropy(_gauss(1, 5, 2, 2)))


@pytest.mark.parametrize(("shape", "k", "match"), [((2, 3, 4), 1, "must be"), ((1, 3, 2, 2), 3, "`k` must be in")])
def test_entropy_rejects_bad_input(shape, k, match):
    with pytest.raises(ValueError, match=match):
        action_chunk_entropy(torch.zeros(shape), k=k)


def test_rnd_novelty_is_low_on_the_training_embeddings_and_high_off_them():
    g = torch.Generator().manual_seed(0)
    train = torch.randn(2000, 8, generator=g)
    target, predictor = rnd_networks(8, seed=0)
    before = rnd_score(target, predictor, train).mean()
    losses = fit_rnd(target, predictor, train, steps=400, lr=3e-3, seed=0)
    assert len(losses) == 400 and losses[-1] < losses[0]
    seen = rnd_score(target, predictor, torch.randn(500, 8, generator=g))  # same distribution, new samples
    novel = rnd_score(target, predictor, 4.0 + 3.0 * torch.randn(500, 8, generator=g))
    assert (seen >= 0).all() and seen.mean() < 0.5 * before
    assert novel.mean() > 5 * seen.mean()


def test_rnd_fit_is_deterministic_for_a_seed():
    train = torch.randn(100, 3, generator=torch.Generator().manual_seed(3))
    outs = []
    for _ in range(2):
        t, p = rnd_networks(3, seed=5)
        fit_rnd(t, p, train, steps=20, seed=5)
        outs.append(rnd_score(t, p, train))
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)


def test_windowed_mean_skips_unscored_replans():
    nan = float("nan")
    h = torch.tensor([[1.0, nan, 3.0, 5.0], [nan, nan, nan, nan], [2.0, nan, nan, nan]])
    torch.testing.assert_close(windowed_mean(h, 2), torch.tensor([4.0, nan, 2.0]), equal_nan=True)
    torch.testing.assert_close(windowed_mean(h, 3), torch.tensor([3.0, nan, 2.0]), equal_nan=True)
    with pytest.raises(ValueError, match="`window` must be >= 1"):
        windowed_mean(h, 0)


def test_fiper_alarm_needs_both_scores_over_their_thresholds():
    high, low = torch.full((1, 3), 9.0), torch.zeros(1, 3)
    assert fiper_alarm(high, high, 1.0, 1.0, 2).tolist() == [True]
    assert fiper_alarm(high, low, 1.0, 1.0, 2).tolist() == [False]
    assert fiper_alarm(low, high, 1.0, 1.0, 2).tolist() == [False]
    assert fiper_alarm(high, high, math.inf, 1.0, 2).tolist() == [False]  # too few calibration episodes
