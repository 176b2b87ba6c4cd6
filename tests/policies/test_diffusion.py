"""Tests for DiffusionPolicy: shapes, seeded replay, batching, and the guided reverse process.

The networks are tiny (down_dims [8, 16]) and untrained: their weights are random (seeded), so
guidance must pull toward the reference on its own, whatever the denoiser predicts. The measured
numbers quoted in comments come from these exact seeds (B = 8 envs, 10-step DDIM, squaredcos_cap_v2).
"""

from __future__ import annotations

import pytest
import torch

from eve_gym.ops.incorporation import masked_rms
from eve_gym.policies.base import GuidedSampleOutput
from eve_gym.policies.diffusion.modeling_diffusion import DiffusionPolicy
from tests.helpers import generator as gen
from tests.helpers import policy_inputs, tiny_policy

N_OBS, D_RAW, H, A = 2, 5, 16, 2




def make_policy(scheduler: str = "ddim", seed: int = 0, **overrides) -> DiffusionPolicy:
    """A tiny untrained policy whose random weights are fixed by ``seed``."""
    return tiny_policy("diffusion", seed=seed, obs_dim=D_RAW, action_dim=A, scheduler=scheduler, **overrides)


def inputs(b: int = 8):
    """Observations, a reference in [-0.25, 0.25] and initial noise, each from its own seed."""
    return policy_inputs(b, N_OBS, D_RAW, H, A)


# --------------------------------------------------------------------------------------------
# sample
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scheduler", ["ddim", "ddpm"])
@pytest.mark.parametrize(("b", "k"), [(1, 1), (3, 4)])
def test_sample_shape_and_dtype(scheduler, b, k):
    out = make_policy(scheduler).sample(torch.randn(b, N_OBS, D_RAW), k, generator=gen())
    assert out.shape == (b, k, H, A)
    assert out.dtype == torch.float32
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("scheduler", ["ddim", "ddpm"])
def test_sample_generator_replays_exactly(scheduler):
    policy, (obs, _, _) = make_policy(scheduler), inputs(3)
    first = policy.sample(obs, 4, generator=gen(7))
    assert torch.equal(first, policy.sample(obs, 4, generator=gen(7)))
    assert not torch.allclose(first, policy.sample(obs, 4, generator=gen(8)))


def test_sample_candidates_differ():
    out = make_policy().sample(inputs(2)[0], 4, generator=gen())
    assert (out[:, 1:] - out[:, :1]).abs().amax() > 1e-3


def test_sample_noise_overrides_generator_for_ddim():
    policy, (obs, _, _) = make_policy(), inputs(2)
    noise = torch.randn(2, 3, H, A, generator=gen(11))
    assert torch.equal(
        policy.sample(obs, 3, noise=noise, generator=gen(1)),
        policy.sample(obs, 3, noise=noise, generator=gen(2)),
    )
    assert torch.equal(policy.sample(obs, 3, noise=noise), policy.sample(obs, 3, generator=gen(11)))


def test_sample_batched_equals_loop_of_single_samples():
    """DDIM (eta = 0) is deterministic given the initial noise, so the (B, K) batch equals B * K calls."""
    policy, (obs, _, _) = make_policy(), inputs(3)
    noise = torch.randn(3, 4, H, A, generator=gen(13))
    batched = policy.sample(obs, 4, noise=noise)
    for b in range(3):
        for k in range(4):
            single = policy.sample(obs[b : b + 1], 1, noise=noise[b : b + 1, k : k + 1])
            # NOTE: rtol 1e-6 because these random weights give |values| up to ~20 (float32 ulp ~2e-6).
            torch.testing.assert_close(batched[b, k], single[0, 0], rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"obs_history": torch.zeros(2, 3, D_RAW)}, r"`obs_history` must be \(B, 2, D\)"),
        ({"noise": torch.zeros(2, 1, H, A)}, r"`noise` must have shape \(2, 4, 16, 2\)"),
    ],
)
def test_sample_rejects_bad_shapes(kwargs, match):
    args = {"obs_history": torch.zeros(2, N_OBS, D_RAW), "num_samples": 4, **kwargs}
    with pytest.raises(ValueError, match=match):
        make_policy().sample(**args)


# --------------------------------------------------------------------------------------------
# guided_sample
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scheduler", ["ddim", "ddpm"])
def test_guided_sample_shapes_and_dtypes(scheduler):
    obs, z, _ = inputs(3)
    out = make_policy(scheduler).guided_sample(obs, z, guidance_scale=2.0, guidance_steps=6, generator=gen())
    assert isinstance(out, GuidedSampleOutput)
    assert out.actions.shape == (3, H, A) and out.actions.dtype == torch.float32
    assert out.max_abs.shape == (3,) and out.max_abs.dtype == torch.float32


def test_guided_sample_generator_replays_exactly():
    policy, (obs, z, _) = make_policy("ddpm"), inputs(3)
    a = policy.guided_sample(obs, z, guidance_scale=2.0, generator=gen(4)).actions
    assert torch.equal(a, policy.guided_sample(obs, z, guidance_scale=2.0, generator=gen(4)).actions)


@pytest.mark.parametrize("guidance_steps", [None, 6])
def test_guided_sample_batched_equals_loop(guidance_steps):
    policy, (obs, z, noise) = make_policy(), inputs(3)
    batched = policy.guided_sample(obs, z, guidance_scale=3.0, guidance_steps=guidance_steps, noise=noise)
    for b in range(3):
        single = policy.guided_sample(
            obs[b : b + 1],
            z[b : b + 1],
            guidance_scale=3.0,
            guidance_steps=guidance_steps,
            noise=noise[b : b + 1],
        )
        torch.testing.assert_close(batched.actions[b], single.actions[0], rtol=1e-6, atol=1e-5)


def test_guided_scale_zero_is_unguided_bitwise_ddim():
    policy, (obs, z, noise) = make_policy(), inputs(4)
    unguided = policy.sample(obs, 1, noise=noise[:, None])[:, 0]
    for steps in (None, 3, 10):
        out = policy.guided_sample(obs, z, guidance_scale=0.0, guidance_steps=steps, noise=noise)
        assert torch.equal(out.actions, unguided)


def test_guided_scale_zero_is_unguided_bitwise_ddpm():
    """DDPM draws per-step noise from the generator: the same generator state gives the same path."""
    policy, (obs, z, _) = make_policy("ddpm"), inputs(4)
    unguided = policy.sample(obs, 1, generator=gen(21))[:, 0]
    out = policy.guided_sample(obs, z, guidance_scale=0.0, generator=gen(21))
    assert torch.equal(out.actions, unguided)


@pytest.mark.parametrize("scheduler", ["ddim", "ddpm"])
def test_guided_no_guided_steps_or_all_false_mask_is_unguided_bitwise(scheduler):
    policy, (obs, z, noise) = make_policy(scheduler), inputs(4)
    unguided = policy.sample(obs, 1, noise=noise[:, None], generator=gen(3))[:, 0]
    zero_steps = policy.guided_sample(
        obs, z, guidance_scale=5.0, guidance_steps=0, noise=noise, generator=gen(3)
    )
    no_mask = policy.guided_sample(
        obs, z, guidance_scale=5.0, mask=torch.zeros(4, H, A, dtype=torch.bool), noise=noise, generator=gen(3)
    )
    assert torch.equal(zero_steps.actions, unguided)
    assert torch.equal(no_mask.actions, unguided)


# Stable range, measured (mean RMS distance to z over 8 envs; unguided = 7.75, these random weights
# give unguided samples up to |24| in normalised units):
#   last 3 steps:  w = 0.5 6.50, 1 5.37, 2 3.47, 3 2.01, 5 0.34 | 8 0.45 (no longer shrinking)
#   last 6 steps:  w = 0.5 4.93, 1 3.02, 2 0.98, 3 0.28, 5 0.097, 8 0.070 | 10 0.89 | 20 297 (diverged)
#   all 10 steps:  w = 0.5 2.58, 1 0.92, 2 0.28, 3 0.17, 5 0.095 | 8 0.18 | 10 20.1 | 20 2.6e5 (diverged)
# So scales up to 5 converge for every choice of guided steps; the all-steps divergence sets in at
# w >= 10 (the first steps of squaredcos_cap_v2 overshoot, see ddim_error_factor in tests/ops).
STABLE_SCALES = [0.0, 0.5, 1.0, 2.0, 3.0, 5.0]


@pytest.mark.parametrize("guidance_steps", [3, 6, None])
def test_guided_ddim_distance_shrinks_as_scale_grows(guidance_steps):
    policy, (obs, z, noise) = make_policy(), inputs()
    dists = [
        masked_rms(policy.guided_sample(obs, z, guidance_scale=w, guidance_steps=guidance_steps,
                                        noise=noise).actions, z)
        .mean()
        .item()
        for w in STABLE_SCALES
    ]
    assert all(b < a for a, b in zip(dists, dists[1:])), dists
    assert dists[-1] < 0.1 * dists[0], dists


def test_guided_ddpm_distance_shrinks_as_scale_grows():
    """DDPM, last 6 steps, same generator seed (so the same per-step noise): unguided 9.26, w = 1 2.01,
    2 0.34, 5 0.105; it diverges sooner than DDIM (w = 10: 62, farther than unguided)."""
    policy, (obs, z, _) = make_policy("ddpm"), inputs()
    dists = [
        masked_rms(policy.guided_sample(obs, z, guidance_scale=w, guidance_steps=6, generator=gen()).actions, z)
        .mean()
        .item()
        for w in (0.0, 1.0, 2.0, 5.0)
    ]
    assert all(b < a for a, b in zip(dists, dists[1:])), dists


def test_guided_ddim_diverges_when_all_steps_are_guided_strongly():
    """Pins the divergence documented above: guiding all 10 DDIM steps at w = 10 ends farther from z
    than the unguided sample, and w = 20 blows up (|x| ~ 1e5 in normalised units)."""
    policy, (obs, z, noise) = make_policy(), inputs()
    unguided = masked_rms(policy.guided_sample(obs, z, guidance_scale=0.0, noise=noise).actions, z).mean()
    at_10 = policy.guided_sample(obs, z, guidance_scale=10.0, noise=noise)
    at_20 = policy.guided_sample(obs, z, guidance_scale=20.0, noise=noise)
    assert masked_rms(at_10.actions, z).mean() > unguided
    assert at_20.max_abs.max() > 1e3


def test_guided_mask_distance_counts_masked_entries_only():
    policy, (obs, z, noise) = make_policy(), inputs(3)
    mask = torch.zeros(3, H, A, dtype=torch.bool)
    mask[:, :, 0] = True
    out = policy.guided_sample(obs, z, guidance_scale=3.0, guidance_steps=6, mask=mask, noise=noise)
    unguided = policy.guided_sample(obs, z, guidance_scale=0.0, mask=mask, noise=noise)
    assert (masked_rms(out.actions, z, mask) < masked_rms(unguided.actions, z, mask)).all()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"reference": torch.zeros(2, H, A)}, r"`reference` must be \(3, 16, 2\)"),
        ({"guidance_scale": -1.0}, "`guidance_scale` must be >= 0, got -1.0"),
        ({"guidance_steps": -2}, "`guidance_steps` must be >= 0"),
    ],
)
def test_guided_sample_rejects_bad_arguments(kwargs, match):
    obs, z, _ = inputs(3)
    args = {"obs_history": obs, "reference": z, "guidance_scale": 1.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        make_policy().guided_sample(**args)


# --------------------------------------------------------------------------------------------
# training loss
# --------------------------------------------------------------------------------------------


def test_compute_loss_is_finite_scalar_and_seeded():
    policy = make_policy()
    obs, actions = torch.randn(6, N_OBS, D_RAW), torch.rand(6, H, A) * 2 - 1
    loss = policy.compute_loss(obs, actions, generator=gen(1))
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert torch.equal(loss, policy.compute_loss(obs, actions, generator=gen(1)))
    loss.backward()
    assert all(p.grad is not None for p in policy.net.parameters() if p.requires_grad)
