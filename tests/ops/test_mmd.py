"""Tests for eve_gym.ops.mmd: analytic values, the estimator's floor, and pins to STAC's code."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from eve_gym.ops.mmd import (
    median_heuristic_gamma,
    mmd_floor,
    mmd_rbf,
    mmd_rbf_batched,
    overlap_segments,
    stac_score,
)

# --------------------------------------------------------------------------------------------
# Reference implementations written for the tests.
# --------------------------------------------------------------------------------------------


def _mmd_double_loop(x: np.ndarray, y: np.ndarray, gamma: float) -> float:
    """The definition, term by term: mean k(x,x') + mean k(y,y') - 2 mean k(x,y), diagonals in."""

    def mean_kernel(a: np.ndarray, b: np.ndarray) -> float:
        total = 0.0
        for ai in a:
            for bj in b:
                total += math.exp(-gamma * float(np.sum((ai - bj) ** 2)))
        return total / (len(a) * len(b))

    return mean_kernel(x, x) + mean_kernel(y, y) - 2.0 * mean_kernel(x, y)


def _sklearn_rbf_kernel(x: np.ndarray, y: np.ndarray, gamma: float | None = None) -> np.ndarray:
    """NumPy equivalent of scikit-learn's ``rbf_kernel`` (scikit-learn is not installed here).

    Mirrors scikit-learn/scikit-learn:sklearn/metrics/pairwise.py, ``rbf_kernel`` calling
    ``euclidean_distances(X, Y, squared=True)``: the expansion ||x||^2 - 2 x.y + ||y||^2, clipped
    at 0, with the diagonal zeroed when X is Y; gamma defaults to 1 / n_features; no factor 1/2.
    """
    if gamma is None:
        gamma = 1.0 / x.shape[1]
    xx = np.einsum("ij,ij->i", x, x)[:, None]
    yy = np.einsum("ij,ij->i", y, y)[None, :]
    d2 = np.maximum(xx - 2.0 * x @ y.T + yy, 0.0)
    if x is y:
        np.fill_diagonal(d2, 0.0)
    return np.exp(-gamma * d2)


def _sentinel_compute_mmd_rbf(
    x: np.ndarray, y: np.ndarray, gamma: float | str | None = None
) -> float:
    """Mirrors agiachris/sentinel:sentinel/bc/ood_detection/error_utils.py, ``compute_mmd_rbf``."""
    if gamma == "median":
        z = np.vstack([x, y])
        distances = np.sum((z[:, np.newaxis, :] - z[np.newaxis, :, :]) ** 2, axis=2)
        gamma = 1.0 / (2 * np.median(distances[distances > 0]))
    xx = _sklearn_rbf_kernel(x, x, gamma)
    yy = _sklearn_rbf_kernel(y, y, gamma)
    xy = _sklearn_rbf_kernel(x, y, gamma)
    return float(xx.mean() + yy.mean() - 2 * xy.mean())


def _sentinel_temporal_error(
    curr_action: np.ndarray,
    prev_action: np.ndarray,
    pred_horizon: int,
    exec_horizon: int,
    action_dim: int,
    gamma: float | str | None = None,
) -> float:
    """Mirrors ``compute_temporal_error(error_fn="mmd_rbf", ignore_gripper=True,
    ignore_rotation=False, num_robots=1)`` in agiachris/sentinel:sentinel/bc/ood_detection/
    error_utils.py, with ``filter_gripper_action`` of .../action_utils.py (gripper at index 0)."""
    prev = prev_action[:, exec_horizon:pred_horizon]
    curr = curr_action[:, : pred_horizon - exec_horizon]
    if action_dim >= 4:
        mask = np.ones(action_dim, dtype=bool)
        mask[::action_dim] = False
        curr, prev = curr[..., mask], prev[..., mask]
    curr = curr.reshape(curr.shape[0], -1)
    prev = prev.reshape(prev.shape[0], -1)
    return _sentinel_compute_mmd_rbf(curr, prev, gamma)


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


# --------------------------------------------------------------------------------------------
# Analytic behaviour.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("gamma", [None, "median", 0.3])
def test_mmd_rbf_set_against_itself_is_zero(gamma):
    x = _rng().normal(size=(12, 5))
    assert mmd_rbf(x, x, gamma) == 0.0
    xt = torch.from_numpy(x).float()
    assert mmd_rbf(xt, xt, gamma).item() == 0.0


def test_mmd_rbf_is_symmetric_and_nonnegative():
    rng = _rng(1)
    for _ in range(20):
        x, y = rng.normal(size=(7, 4)), rng.normal(size=(9, 4)) * 2
        for gamma in (None, "median", 2.0):
            assert mmd_rbf(x, y, gamma) >= -1e-12
            assert mmd_rbf(x, y, gamma) == pytest.approx(mmd_rbf(y, x, gamma), abs=1e-12)


def test_mmd_rbf_far_apart_sets_hand_value():
    # Kxy ~ 0; Kxx = Kyy = [[1, e^{-1/2}], [e^{-1/2}, 1]] with gamma = 1/D = 1/2.
    x = np.array([[0.0, 0.0], [1.0, 0.0]])
    assert mmd_rbf(x, x + 100.0) == pytest.approx(1.0 + math.exp(-0.5), abs=1e-12)


def test_mmd_floor_formula():
    assert mmd_floor(8, 8) == 0.25
    assert mmd_floor(40, 40) == pytest.approx(0.05)
    assert mmd_floor(4, 12, 0.5) == pytest.approx((1 / 4 + 1 / 12) * 0.5)
    with pytest.raises(ValueError, match="num_x"):
        mmd_floor(0, 3)
    with pytest.raises(ValueError, match="mean_kernel"):
        mmd_floor(3, 3, 1.5)


def test_mmd_identical_distributions_sit_at_the_floor():
    # K=40 candidates, D=96 features, unit normal: with gamma = 1/D the pair kernel has mean
    # kappa = E exp(-2 chi2_D / D) = (1 + 4/D)^(-D/2), so the floor is (2/K)(1 - kappa) ~ 0.0430.
    g = torch.Generator().manual_seed(0)
    k, d, b = 40, 96, 512
    x = torch.randn(b, k, d, generator=g, dtype=torch.float64)
    y = torch.randn(b, k, d, generator=g, dtype=torch.float64)
    kappa = (1 + 4 / d) ** (-d / 2)
    scores = mmd_rbf_batched(x, y)
    assert scores.mean().item() == pytest.approx(mmd_floor(k, k, kappa), rel=0.02)
    # The median heuristic sets the typical kernel value to about e^{-1/2}.
    median_scores = mmd_rbf_batched(x, y, "median")
    assert median_scores.mean().item() == pytest.approx(mmd_floor(k, k, math.exp(-0.5)), rel=0.03)


def test_mmd_small_bandwidth_floor_is_exactly_two_over_k():
    # With every off-diagonal kernel value ~0, any two sets of K distinct points score 2/K.
    g = torch.Generator().manual_seed(1)
    x = torch.randn(3, 8, 20, generator=g, dtype=torch.float64) * 10
    y = torch.randn(3, 8, 20, generator=g, dtype=torch.float64) * 10
    torch.testing.assert_close(
        mmd_rbf_batched(x, y, 1.0), torch.full((3,), 2 / 8, dtype=torch.float64)
    )


def test_mmd_separated_distributions_score_high():
    g = torch.Generator().manual_seed(2)
    k, d = 32, 24
    x = torch.randn(4, k, d, generator=g, dtype=torch.float64)
    y_same = torch.randn(4, k, d, generator=g, dtype=torch.float64)
    y_far = torch.randn(4, k, d, generator=g, dtype=torch.float64) + 3.0
    for gamma in (None, "median"):
        same, far = mmd_rbf_batched(x, y_same, gamma), mmd_rbf_batched(x, y_far, gamma)
        assert torch.all(far > 5 * same)
        assert torch.all(far > 5 * mmd_floor(k, k))


# --------------------------------------------------------------------------------------------
# Pins against the definition and against STAC's code.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("gamma", [None, "median", 0.3, 5.0])
@pytest.mark.parametrize(("n", "m", "d"), [(6, 6, 3), (5, 9, 7), (1, 4, 2)])
def test_mmd_rbf_matches_double_loop_and_sentinel(gamma, n, m, d):
    rng = _rng(n * 100 + m * 10 + d)
    x, y = rng.normal(size=(n, d)), rng.normal(loc=0.5, size=(m, d))
    ours = mmd_rbf(x, y, gamma)
    sentinel = _sentinel_compute_mmd_rbf(x, y, gamma)
    if gamma is None:
        g = 1.0 / d
    elif gamma == "median":
        g = float(median_heuristic_gamma(torch.from_numpy(x)[None], torch.from_numpy(y)[None]))
    else:
        g = gamma
    assert ours == pytest.approx(sentinel, abs=1e-6)
    assert ours == pytest.approx(_mmd_double_loop(x, y, g), abs=1e-6)


def test_stac_score_matches_sentinel_temporal_error():
    # Sentinel's mobile setting: H=16, exec horizon 4, one robot, gripper at index 0 dropped.
    rng = _rng(3)
    k, h, a = 32, 16, 4
    prev = rng.normal(size=(k, h, a))
    curr = np.concatenate([prev[:, 4:], rng.normal(size=(k, 4, a))], axis=1)
    curr = curr + rng.normal(scale=0.3, size=curr.shape)
    for gamma in (None, "median"):
        ours = stac_score(prev, curr, n_action_steps=4, gamma=gamma, action_dims=[1, 2, 3])
        ref = _sentinel_temporal_error(
            curr, prev, pred_horizon=h, exec_horizon=4, action_dim=a, gamma=gamma
        )
        assert isinstance(ours, float)
        assert ours == pytest.approx(ref, abs=1e-6)


def test_stac_score_default_gamma_uses_overlap_feature_count():
    rng = _rng(4)
    prev, curr = rng.normal(size=(6, 10, 3)), rng.normal(size=(6, 10, 3))
    # D = (H - k) * A' = (10 - 3) * 2.
    explicit = stac_score(prev, curr, 3, gamma=1.0 / 14, action_dims=[0, 2])
    assert stac_score(prev, curr, 3, action_dims=[0, 2]) == pytest.approx(explicit, abs=1e-12)


def test_stac_score_consistent_plans_score_zero():
    g = torch.Generator().manual_seed(0)
    chunks = torch.randn(3, 8, 16, 5, generator=g)
    shifted = torch.roll(chunks, shifts=-4, dims=2)  # overlap identical, tail arbitrary
    torch.testing.assert_close(stac_score(chunks, shifted, 4), torch.zeros(3))
    assert torch.all(stac_score(chunks, shifted + 1.0, 4) > 0.1)


# --------------------------------------------------------------------------------------------
# Median heuristic.
# --------------------------------------------------------------------------------------------


def test_median_heuristic_gamma_hand_value_and_duplicates():
    x = torch.tensor([[[0.0], [1.0]]], dtype=torch.float64)
    y = torch.tensor([[[3.0]]], dtype=torch.float64)
    # d2 > 0: 1, 1, 4, 4, 9, 9 -> median 4 -> gamma 1/8.
    assert median_heuristic_gamma(x, y).item() == pytest.approx(1 / 8)
    # Duplicate rows give exact zeros, which are dropped: same median.
    x_dup = torch.tensor([[[0.0], [1.0], [1.0]]], dtype=torch.float64)
    z = np.array([0.0, 1.0, 1.0, 3.0])
    d2 = (z[:, None] - z[None, :]) ** 2
    expected = 1.0 / (2 * np.median(d2[d2 > 0]))
    assert median_heuristic_gamma(x_dup, y).item() == pytest.approx(expected)


@pytest.mark.parametrize(("n", "m"), [(3, 4), (4, 4), (2, 7)])
def test_median_heuristic_gamma_matches_numpy_median_batched(n, m):
    rng = _rng(n + m)
    x, y = rng.normal(size=(5, n, 3)), rng.normal(size=(5, m, 3))
    got = median_heuristic_gamma(torch.from_numpy(x), torch.from_numpy(y))
    for b in range(5):
        z = np.vstack([x[b], y[b]])
        d2 = np.sum((z[:, None] - z[None]) ** 2, axis=-1)
        assert got[b].item() == pytest.approx(1.0 / (2 * np.median(d2[d2 > 0])), rel=1e-12)


def test_median_gamma_all_identical_points_scores_zero():
    x = np.ones((4, 3))
    assert mmd_rbf(x, x, "median") == 0.0
    assert median_heuristic_gamma(torch.ones(1, 4, 3), torch.ones(1, 2, 3)).item() == 1.0


# --------------------------------------------------------------------------------------------
# Backends, dtypes and batching.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("gamma", [None, "median", 0.7])
def test_mmd_rbf_torch_and_numpy_agree(gamma):
    rng = _rng(5)
    x, y = rng.normal(size=(10, 6)), rng.normal(size=(8, 6))
    ref = mmd_rbf(x, y, gamma)
    t64 = mmd_rbf(torch.from_numpy(x), torch.from_numpy(y), gamma)
    t32 = mmd_rbf(torch.from_numpy(x).float(), torch.from_numpy(y).float(), gamma)
    assert isinstance(ref, float)
    assert isinstance(t64, torch.Tensor) and t64.ndim == 0 and t64.dtype == torch.float64
    assert t32.dtype == torch.float32
    assert t64.item() == pytest.approx(ref, abs=1e-12)
    assert t32.item() == pytest.approx(ref, abs=1e-5)
    # A numpy operand next to a tensor is converted onto the tensor's device.
    assert mmd_rbf(torch.from_numpy(x), y, gamma).item() == pytest.approx(ref, abs=1e-12)


@pytest.mark.parametrize("gamma", [None, "median", 0.2])
def test_mmd_rbf_batched_equals_loop(gamma):
    g = torch.Generator().manual_seed(6)
    x = torch.randn(5, 7, 4, generator=g, dtype=torch.float64)
    y = torch.randn(5, 9, 4, generator=g, dtype=torch.float64) * 1.5
    loop = torch.stack([mmd_rbf(x[b], y[b], gamma) for b in range(5)])
    torch.testing.assert_close(mmd_rbf_batched(x, y, gamma), loop, rtol=0, atol=1e-12)


def test_mmd_rbf_batched_tensor_gamma_per_row():
    g = torch.Generator().manual_seed(7)
    x = torch.randn(3, 5, 2, generator=g, dtype=torch.float64)
    y = torch.randn(3, 5, 2, generator=g, dtype=torch.float64)
    gammas = torch.tensor([0.1, 1.0, 10.0], dtype=torch.float64)
    loop = torch.stack([mmd_rbf(x[b], y[b], float(gammas[b])) for b in range(3)])
    torch.testing.assert_close(mmd_rbf_batched(x, y, gammas), loop)


@pytest.mark.parametrize("gamma", [None, "median"])
def test_stac_score_batched_equals_loop_and_backends(gamma):
    g = torch.Generator().manual_seed(8)
    prev = torch.randn(4, 6, 12, 5, generator=g, dtype=torch.float64)
    curr = torch.randn(4, 6, 12, 5, generator=g, dtype=torch.float64)
    batched = stac_score(prev, curr, 4, gamma=gamma, action_dims=[0, 1, 2, 4])
    assert batched.shape == (4,)
    loop = torch.stack([stac_score(prev[b], curr[b], 4, gamma, [0, 1, 2, 4]) for b in range(4)])
    torch.testing.assert_close(batched, loop, rtol=0, atol=1e-12)
    as_numpy = stac_score(prev.numpy(), curr.numpy(), 4, gamma, [0, 1, 2, 4])
    assert isinstance(as_numpy, np.ndarray) and as_numpy.dtype == np.float64
    np.testing.assert_allclose(as_numpy, batched.numpy(), atol=1e-12)


def test_overlap_segments_layout():
    prev = torch.arange(2 * 4 * 3, dtype=torch.float64).reshape(1, 2, 4, 3)
    p, c = overlap_segments(prev, prev, 1, action_dims=[2, 0])
    # Row-major over (time, kept dims), in the order given.
    assert p[0, 0].tolist() == [5.0, 3.0, 8.0, 6.0, 11.0, 9.0]
    assert c[0, 0].tolist() == [2.0, 0.0, 5.0, 3.0, 8.0, 6.0]
    p_all, _ = overlap_segments(prev, prev, 3)
    assert p_all[0, 1].tolist() == [21.0, 22.0, 23.0]


def test_stac_score_allows_different_candidate_counts():
    rng = _rng(9)
    prev, curr = rng.normal(size=(5, 8, 3)), rng.normal(size=(7, 8, 3))
    ref = _sentinel_temporal_error(curr, prev, 8, 2, action_dim=3)
    assert stac_score(prev, curr, 2) == pytest.approx(ref, abs=1e-6)


# --------------------------------------------------------------------------------------------
# Bad inputs.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("x_shape", "y_shape", "match"),
    [
        ((4,), (4, 2), "must be"),
        ((4, 2), (4, 3), "must be"),
        ((0, 2), (4, 2), "non-empty"),
        ((3, 2, 1), (3, 2), "must be"),
    ],
)
def test_mmd_rbf_bad_shapes_raise(x_shape, y_shape, match):
    with pytest.raises(ValueError, match=match):
        mmd_rbf(np.zeros(x_shape), np.zeros(y_shape))


def test_mmd_rbf_batched_bad_batch_raises():
    with pytest.raises(ValueError, match=r"\(B, N, D\)"):
        mmd_rbf_batched(torch.zeros(2, 3, 4), torch.zeros(3, 3, 4))
    with pytest.raises(ValueError, match="shape"):
        mmd_rbf_batched(torch.zeros(2, 3, 4), torch.zeros(2, 3, 4), torch.ones(3))


@pytest.mark.parametrize(
    ("gamma", "error"),
    [
        ("mean", ValueError),
        (0.0, ValueError),
        (-1.0, ValueError),
        (float("nan"), ValueError),
        (True, TypeError),
    ],
)
def test_mmd_rbf_bad_gamma_raises(gamma, error):
    with pytest.raises(error, match="gamma"):
        mmd_rbf(np.zeros((3, 2)), np.ones((3, 2)), gamma)


@pytest.mark.parametrize(
    ("prev_shape", "curr_shape", "k", "dims", "match"),
    [
        ((4, 8, 3), (4, 8, 3), 8, None, "n_action_steps"),
        ((4, 8, 3), (4, 8, 3), 9, None, "n_action_steps"),
        ((4, 8, 3), (4, 8, 3), 0, None, "n_action_steps"),
        ((4, 8, 3), (4, 6, 3), 2, None, "share B, H and A"),
        ((2, 4, 8, 3), (3, 4, 8, 3), 2, None, "share B, H and A"),
        ((8, 3), (8, 3), 2, None, r"\(K, H, A\) or both \(B, K, H, A\)"),
        ((4, 8, 3), (1, 4, 8, 3), 2, None, r"\(K, H, A\) or both"),
        ((4, 8, 3), (4, 8, 3), 2, [3], "action_dims"),
        ((4, 8, 3), (4, 8, 3), 2, [], "action_dims"),
        ((4, 8, 3), (4, 8, 3), 2, [0, -3], "repeat"),
    ],
)
def test_stac_score_bad_inputs_raise(prev_shape, curr_shape, k, dims, match):
    with pytest.raises(ValueError, match=match):
        stac_score(np.zeros(prev_shape), np.zeros(curr_shape), k, action_dims=dims)


def test_stac_score_non_int_steps_raise():
    with pytest.raises(TypeError, match="n_action_steps"):
        stac_score(np.zeros((2, 8, 3)), np.zeros((2, 8, 3)), 2.0)  # type: ignore[arg-type]
