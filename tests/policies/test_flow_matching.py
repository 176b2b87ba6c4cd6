"""Tests for FlowMatchingPolicy: the Euler integrator, its time convention, and EVE / RTC guidance.

The networks are tiny (down_dims [8, 16]) and untrained (seeded random weights); the numbers
quoted in comments were measured with these seeds (B = 8 envs, 10 Euler steps).
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from eve_gym.ops.incorporation import masked_rms
from eve_gym.policies.configuration import PolicyConfig
from eve_gym.policies.flow_matching.modeling_flow_matching import TIME_SCALE, FlowMatchingPolicy
from tests.helpers import generator as gen
from tests.helpers import policy_inputs, tiny_policy

N_OBS, D_RAW, H, A = 2, 5, 16, 2




def make_policy(mode: str = "eve", seed: int = 0, **overrides) -> FlowMatchingPolicy:
    policy = tiny_policy("flow_matching", seed=seed, obs_dim=D_RAW, action_dim=A, **overrides)
    policy.guidance_mode = mode
    return policy


def inputs(b: int = 8):
    return policy_inputs(b, N_OBS, D_RAW, H, A)


class ConstantVelocity(nn.Module):
    """A stand-in denoiser: predicts ``value`` everywhere and records the times it is called at."""

    def __init__(self, value: float) -> None:
        super().__init__()
        self.value, self.times = value, []

    def forward(self, x, t, cond):
        self.times.append(float(t[0]))
        return torch.full_like(x, self.value) + 0 * x  # + 0 * x keeps the graph for RTC's VJP


# --------------------------------------------------------------------------------------------
# sample
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("b", "k"), [(1, 1), (3, 4)])
def test_sample_shape_and_dtype(b, k):
    out = make_policy().sample(torch.randn(b, N_OBS, D_RAW), k, generator=gen())
    assert out.shape == (b, k, H, A) and out.dtype == torch.float32
    assert torch.isfinite(out).all()


def test_sample_generator_replays_exactly():
    policy, (obs, _, _) = make_policy(), inputs(3)
    first = policy.sample(obs, 4, generator=gen(7))
    assert torch.equal(first, policy.sample(obs, 4, generator=gen(7)))
    assert not torch.allclose(first, policy.sample(obs, 4, generator=gen(8)))
    assert (first[:, 1:] - first[:, :1]).abs().amax() > 1e-3  # candidates differ


def test_sample_batched_equals_loop_of_single_samples():
    policy, (obs, _, _) = make_policy(), inputs(3)
    noise = torch.randn(3, 4, H, A, generator=gen(13))
    batched = policy.sample(obs, 4, noise=noise)
    for b in range(3):
        for k in range(4):
            single = policy.sample(obs[b : b + 1], 1, noise=noise[b : b + 1, k : k + 1])
            torch.testing.assert_close(batched[b, k], single[0, 0], rtol=1e-6, atol=1e-5)


def test_sample_time_runs_from_noise_to_data():
    """tau = 0 is noise, 1 is data: Euler steps at tau = i / n, and a constant velocity integrates
    exactly to noise + v (the analytic pin of huggingface/lerobot's flow-matching tests)."""
    policy = make_policy(num_inference_steps=4)
    policy.net = ConstantVelocity(0.25)
    noise = torch.randn(2, 3, H, A, generator=gen(1))
    out = policy.sample(torch.zeros(2, N_OBS, D_RAW), 3, noise=noise)
    torch.testing.assert_close(out, noise + 0.25)
    assert policy.net.times == pytest.approx([0.0, 0.25 * TIME_SCALE, 0.5 * TIME_SCALE, 0.75 * TIME_SCALE])


def test_guided_velocity_pulls_constant_flow_to_reference():
    """With v = 0 everywhere, a strongly guided EVE flow moves the sample from the noise toward z."""
    policy = make_policy()
    policy.net = ConstantVelocity(0.0)
    _, z, noise = inputs(2)
    out = policy.guided_sample(torch.zeros(2, N_OBS, D_RAW), z, guidance_scale=5.0, noise=noise)
    assert (masked_rms(out.actions, z) < 0.1 * (noise - z).pow(2).mean(dim=(1, 2)).sqrt()).all()


# --------------------------------------------------------------------------------------------
# guided_sample
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["eve", "rtc"])
def test_guided_sample_shapes_and_dtypes(mode):
    obs, z, _ = inputs(3)
    out = make_policy(mode).guided_sample(obs, z, guidance_scale=1.0, guidance_steps=6, generator=gen())
    assert out.actions.shape == (3, H, A) and out.actions.dtype == torch.float32
    assert out.max_abs.shape == (3,)


# NOTE: RTC's vector-Jacobian product through these random weights amplifies float32 roundoff (the
# batched and per-env backward passes sum in different orders): they differ by up to ~4e-4 here,
# while the same comparison in float64 agrees to 1e-13, so the rule itself is batch-invariant.
@pytest.mark.parametrize(("mode", "atol"), [("eve", 1e-5), ("rtc", 1e-3)])
def test_guided_sample_batched_equals_loop(mode, atol):
    policy, (obs, z, noise) = make_policy(mode), inputs(3)
    batched = policy.guided_sample(obs, z, guidance_scale=1.0, noise=noise)
    for b in range(3):
        single = policy.guided_sample(
            obs[b : b + 1], z[b : b + 1], guidance_scale=1.0, noise=noise[b : b + 1]
        )
        torch.testing.assert_close(batched.actions[b], single.actions[0], rtol=1e-6, atol=atol)


@pytest.mark.parametrize("mode", ["eve", "rtc"])
def test_guided_scale_zero_steps_zero_or_empty_mask_is_unguided_bitwise(mode):
    policy, (obs, z, noise) = make_policy(mode), inputs(4)
    unguided = policy.sample(obs, 1, noise=noise[:, None])[:, 0]
    runs = [
        dict(guidance_scale=0.0),
        dict(guidance_scale=0.0, guidance_steps=3),
        dict(guidance_scale=3.0, guidance_steps=0),
        dict(guidance_scale=3.0, mask=torch.zeros(4, H, A, dtype=torch.bool)),
    ]
    for kwargs in runs:
        assert torch.equal(policy.guided_sample(obs, z, noise=noise, **kwargs).actions, unguided), kwargs


def test_guided_modes_differ():
    obs, z, noise = inputs(2)
    eve = make_policy("eve").guided_sample(obs, z, guidance_scale=1.0, noise=noise).actions
    rtc = make_policy("rtc").guided_sample(obs, z, guidance_scale=1.0, noise=noise).actions
    assert not torch.allclose(eve, rtc)


# EVE rule, measured (unguided 1.10): distance shrinks monotonically for every scale tried, up to 20:
#   all steps: w = 1 0.62, 2 0.34, 5 0.075, 10 0.043, 20 0.034;  last 6: 1 0.89, 5 0.34, 10 0.077, 20 0.032.
# (Linearly, the first Euler step has gain 1 - gamma (1 - tau)^2 dt, so it overshoots past gamma = 20.)
@pytest.mark.parametrize("guidance_steps", [3, 6, None])
def test_guided_eve_distance_shrinks_as_scale_grows(guidance_steps):
    policy, (obs, z, noise) = make_policy("eve"), inputs()
    dists = [
        masked_rms(policy.guided_sample(obs, z, guidance_scale=w, guidance_steps=guidance_steps,
                                        noise=noise).actions, z)
        .mean()
        .item()
        for w in (0.0, 0.5, 1.0, 2.0, 5.0, 10.0)
    ]
    assert all(b < a for a, b in zip(dists, dists[1:])), dists


# RTC rule (guidance_scale multiplies min(w(tau), 5)), measured (unguided 1.10):
#   all steps: scale 0.5 0.17, 1 0.060, 2 0.059 | 3 0.12, 5 0.87 | 8 131 (diverged)
#   last 6:    scale 0.5 0.39, 1 0.12, 2 0.041 | 3 0.15, 5 0.83 | 8 9.9 (diverged)
# RTC's own setting is scale 1 (beta_max = 5 is the strength); beyond ~2 the Euler step overshoots.
@pytest.mark.parametrize("guidance_steps", [3, 6, None])
def test_guided_rtc_pulls_toward_reference(guidance_steps):
    policy, (obs, z, noise) = make_policy("rtc"), inputs()
    dists = [
        masked_rms(policy.guided_sample(obs, z, guidance_scale=w, guidance_steps=guidance_steps,
                                        noise=noise).actions, z)
        .mean()
        .item()
        for w in (0.0, 0.5, 1.0)
    ]
    assert all(b < a for a, b in zip(dists, dists[1:])), dists
    assert dists[-1] < 0.25 * dists[0], dists


def test_guided_rtc_diverges_at_large_scale():
    policy, (obs, z, noise) = make_policy("rtc"), inputs()
    unguided = masked_rms(policy.guided_sample(obs, z, guidance_scale=0.0, noise=noise).actions, z).mean()
    assert masked_rms(policy.guided_sample(obs, z, guidance_scale=8.0, noise=noise).actions, z).mean() > 10 * unguided


@pytest.mark.parametrize(("mode", "scale"), [("eve", 5.0), ("rtc", 1.0)])
def test_guided_mask_pulls_masked_entries(mode, scale):
    policy, (obs, z, noise) = make_policy(mode), inputs(4)
    mask = torch.zeros(4, H, A, dtype=torch.bool)
    mask[:, :8] = True
    guided = policy.guided_sample(obs, z, guidance_scale=scale, mask=mask, noise=noise)
    unguided = policy.guided_sample(obs, z, guidance_scale=0.0, mask=mask, noise=noise)
    assert masked_rms(guided.actions, z, mask).mean() < 0.5 * masked_rms(unguided.actions, z, mask).mean()


def test_compute_loss_is_finite_scalar_and_seeded():
    policy = make_policy()
    obs, actions = torch.randn(6, N_OBS, D_RAW), torch.rand(6, H, A) * 2 - 1
    loss = policy.compute_loss(obs, actions, generator=gen(1))
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert torch.equal(loss, policy.compute_loss(obs, actions, generator=gen(1)))


# --------------------------------------------------------------------------------------------
# stochastic sampling options (off by default)
# --------------------------------------------------------------------------------------------


def test_sampling_options_default_to_the_shipped_sampler():
    policy, (obs, _, _) = make_policy(), inputs(2)
    assert policy.sampling.is_default
    shipped = policy.sample(obs, 4, generator=gen(3))
    policy.set_sampling(temperature=1.0, mix=0.0, mix_steps=4)
    assert policy.sampling.is_default
    assert torch.equal(policy.sample(obs, 4, generator=gen(3)), shipped)


@pytest.mark.parametrize("keep_nominal", [True, False])
def test_temperature_scales_the_initial_noise_of_exploring_candidates(keep_nominal):
    """With v = 0 the sample is its initial noise: candidates 1.. start from T * noise."""
    policy = make_policy()
    policy.net = ConstantVelocity(0.0)
    policy.set_sampling(temperature=2.5, keep_nominal=keep_nominal)
    noise = torch.randn(2, 4, H, A, generator=gen(1))
    out = policy.sample(torch.zeros(2, N_OBS, D_RAW), 4, noise=noise)
    torch.testing.assert_close(out[:, 1:], 2.5 * noise[:, 1:])
    torch.testing.assert_close(out[:, 0], noise[:, 0] if keep_nominal else 2.5 * noise[:, 0])


def test_mix_keeps_the_nominal_candidate_and_the_generator_stream():
    """Mixing re-draws noise for candidates 1.. from a child generator: candidate 0 and every later
    draw of the sampler's generator are the shipped ones (a base arm is unchanged), and it replays."""
    policy, (obs, _, _) = make_policy(), inputs(3)
    g = gen(11)
    shipped, shipped_next = policy.sample(obs, 5, generator=g), torch.randn(4, generator=g)
    policy.set_sampling(mix=0.6, mix_steps=4)
    g = gen(11)
    mixed, mixed_next = policy.sample(obs, 5, generator=g), torch.randn(4, generator=g)
    assert torch.equal(mixed[:, 0], shipped[:, 0])
    assert torch.equal(mixed_next, shipped_next)
    assert (mixed[:, 1:] - shipped[:, 1:]).abs().amax() > 1e-2
    assert torch.equal(policy.sample(obs, 5, generator=gen(11)), mixed)


def test_sampling_options_cannot_spread_a_collapsed_field():
    """A field that sends every noise to one chunk c (v = (c - A) / (1 - tau), a point mass) gives K
    copies of c whatever the temperature or mixing: the options act on the noise, so they widen only
    a field that keeps information from it (why a measured spread, not the option, is the result)."""
    policy = make_policy(num_inference_steps=4)

    class PointMass(nn.Module):
        def forward(self, x, t, cond):
            return (0.3 - x) / (1 - t[:, None, None] / TIME_SCALE)

    policy.net = PointMass()
    obs = torch.zeros(1, N_OBS, D_RAW)
    for options in ({}, {"temperature": 3.0}, {"mix": 1.0, "mix_steps": 3}):
        policy.set_sampling(**options)
        torch.testing.assert_close(policy.sample(obs, 8, generator=gen(2)), torch.full((1, 8, H, A), 0.3))


def test_set_sampling_rejects_bad_options():
    policy = make_policy()
    with pytest.raises(ValueError, match="unknown sampling options"):
        policy.set_sampling(temprature=2.0)
    with pytest.raises(ValueError, match="temperature"):
        policy.set_sampling(temperature=0.0)
    with pytest.raises(ValueError, match="mix"):
        policy.set_sampling(mix=1.5)
    with pytest.raises(ValueError, match="mix_steps"):
        policy.set_sampling(mix_steps=1.5)
    assert policy.sampling.is_default


def test_diffusion_takes_temperature_but_refuses_mix():
    from eve_gym.policies.diffusion.modeling_diffusion import DiffusionPolicy

    cfg = PolicyConfig(obs_dim_raw=D_RAW, action_dim=A, action_low=[-1.0] * A, action_high=[1.0] * A,
                       down_dims=[8, 16], num_inference_steps=3)
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg).eval()
    obs = torch.zeros(1, N_OBS, D_RAW)
    shipped = policy.sample(obs, 4, generator=gen(4))
    policy.set_sampling(temperature=2.0)
    warm = policy.sample(obs, 4, generator=gen(4))
    assert torch.equal(warm[:, 0], shipped[:, 0]) and not torch.allclose(warm[:, 1:], shipped[:, 1:])
    with pytest.raises(ValueError, match="flow-matching option"):
        policy.set_sampling(mix=0.5, mix_steps=2)
