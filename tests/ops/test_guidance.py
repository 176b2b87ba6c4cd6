"""Tests for eve_gym.ops.guidance: the guided rules, RTC's weight, DDIM's error factor, step masks."""

from __future__ import annotations

import math

import pytest
import torch
from diffusers import DDIMScheduler

from eve_gym.eval.config import ArmConfig
from eve_gym.ops.guidance import (
    ddim_error_factor,
    guided_epsilon,
    guided_step_mask,
    guided_velocity,
    rtc_guidance_weight,
    stochastic_flow_step,
)

NUM_TRAIN_TIMESTEPS, NUM_INFERENCE_STEPS = 100, 10  # the project's PolicyConfig defaults




def _ddim() -> DDIMScheduler:
    """The inference scheduler DiffusionPolicy builds from the default PolicyConfig."""
    s = DDIMScheduler(
        num_train_timesteps=NUM_TRAIN_TIMESTEPS,
        beta_schedule="squaredcos_cap_v2",
        prediction_type="epsilon",
        clip_sample=False,
        set_alpha_to_one=True,
    )
    s.set_timesteps(NUM_INFERENCE_STEPS)
    return s


def _alpha_pairs(s: DDIMScheduler) -> list[tuple[float, float]]:
    """(alpha_bar_t, alpha_bar_prev) of every inference step, in execution order, as DDIM reads them."""
    ratio = s.config.num_train_timesteps // s.num_inference_steps
    pairs = []
    for t in s.timesteps.tolist():
        prev = t - ratio
        ab_prev = float(s.alphas_cumprod[prev]) if prev >= 0 else float(s.final_alpha_cumprod)
        pairs.append((float(s.alphas_cumprod[t]), ab_prev))
    return pairs


def _factors(guidance_scale: float) -> list[float]:
    return [ddim_error_factor(ab, ab_prev, guidance_scale) for ab, ab_prev in _alpha_pairs(_ddim())]


# --------------------------------------------------------------------------------------------
# guided_epsilon / guided_velocity
# --------------------------------------------------------------------------------------------


def test_guided_epsilon_adds_scaled_gradient():
    eps, x, z = torch.tensor([0.1, -0.2]), torch.tensor([1.0, 2.0]), torch.tensor([0.0, 3.0])
    torch.testing.assert_close(guided_epsilon(eps, x, z, 2.0), torch.tensor([2.1, -2.2]))


def test_guided_epsilon_scale_zero_returns_input_unchanged():
    eps = torch.randn(3, 4, 2, generator=torch.Generator().manual_seed(0))
    assert guided_epsilon(eps, torch.ones_like(eps), torch.zeros_like(eps), 0.0) is eps


def test_guided_epsilon_mask_limits_guidance():
    eps, x, z = torch.zeros(2, 3), torch.ones(2, 3), torch.zeros(2, 3)
    mask = torch.tensor([[True, False, True], [False, False, False]])
    out = guided_epsilon(eps, x, z, 1.5, mask)
    torch.testing.assert_close(out, 1.5 * mask.float())


def test_guided_velocity_matches_formula():
    """v' = v - gamma (1 - tau) (A_tau + (1 - tau) v - A_ref)  (EVE App. D, Eq. 12-14)."""
    g = torch.Generator().manual_seed(1)
    v, x, z = (torch.randn(4, 3, generator=g) for _ in range(3))
    tau, gamma = 0.3, 1.7
    expected = v - gamma * (1 - tau) * (x + (1 - tau) * v - z)
    torch.testing.assert_close(guided_velocity(v, x, tau, z, gamma), expected)


def test_guided_velocity_scale_zero_and_mask():
    v = torch.randn(2, 3, generator=torch.Generator().manual_seed(2))
    assert guided_velocity(v, torch.ones(2, 3), 0.5, torch.zeros(2, 3), 0.0) is v
    out = guided_velocity(
        v, torch.ones(2, 3), 0.5, torch.zeros(2, 3), 3.0, torch.zeros(2, 3, dtype=torch.bool)
    )
    assert torch.equal(out, v)


def test_guided_velocity_at_data_time_is_unguided():
    """At tau = 1 the clean estimate is the sample itself and (1 - tau) = 0: no pull."""
    v = torch.randn(5, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(guided_velocity(v, torch.zeros(5), 1.0, torch.ones(5), 10.0), v)


# --------------------------------------------------------------------------------------------
# rtc_guidance_weight
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("tau", "expected"),
    [
        (0.2, 4.25),
        (0.8, 4.25),
        (0.5, 2.0),
        (0.0, 5.0),
        (1.0, 5.0),
        (0.05, 5.0),
        (0.99, 5.0),
        (-0.1, 5.0),
        (1.5, 5.0),
    ],
)
def test_rtc_guidance_weight_values(tau, expected):
    assert rtc_guidance_weight(tau) == pytest.approx(expected)


@pytest.mark.parametrize("tau", [0.15, 0.3, 0.5, 0.7, 0.85])
def test_rtc_guidance_weight_matches_rtc_form(tau):
    """Real-Time Chunking (Black et al. 2025, Eq. 5): min(beta, ((1 - tau) / tau) / r^2),
    r^2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2)."""
    r2 = (1 - tau) ** 2 / (tau**2 + (1 - tau) ** 2)
    assert rtc_guidance_weight(tau, beta_max=100.0) == pytest.approx(((1 - tau) / tau) / r2)


def test_rtc_guidance_weight_beta_max_clips():
    assert rtc_guidance_weight(0.5, beta_max=1.0) == 1.0
    assert rtc_guidance_weight(0.0, beta_max=2.5) == 2.5


# --------------------------------------------------------------------------------------------
# ddim_error_factor
# --------------------------------------------------------------------------------------------


def test_ddim_error_factor_unguided_is_signal_ratio():
    assert ddim_error_factor(0.25, 0.64, 0.0) == pytest.approx(math.sqrt(0.64 / 0.25))


def test_ddim_error_factor_matches_scheduler_step():
    """The factor is exact for a denoiser whose eps does not depend on the sample: one guided
    ``DDIMScheduler.step`` maps a deviation d from z to f * d (eps and z terms cancel in the difference)."""
    s = _ddim()
    g = torch.Generator().manual_seed(0)
    z, d, eps = (torch.randn(1, 16, 4, generator=g, dtype=torch.float64) for _ in range(3))
    for w in (0.0, 1.0, 2.0, 5.0):
        for t, (ab, ab_prev) in zip(s.timesteps, _alpha_pairs(s)):

            def step(x, w=w, t=t):
                return s.step(guided_epsilon(eps, x, z, w), t, x, eta=0.0).prev_sample

            got = step(z + d) - step(z)
            torch.testing.assert_close(got, ddim_error_factor(ab, ab_prev, w) * d, rtol=1e-5, atol=1e-7)


def test_ddim_error_factor_below_one_for_default_guidance():
    """The eval defaults for a diffusion policy (ArmConfig takes the policy's scale: 2 for the diffusion family;
    the last 6 of 10 DDIM steps) contract on every guided step."""
    from eve_gym.policies.configuration import GUIDANCE_SCALE_BY_FAMILY

    arm = ArmConfig()
    assert arm.guidance_scale is None  # the policy's own
    guided = guided_step_mask(NUM_INFERENCE_STEPS, arm.guidance_steps)
    factors = _factors(GUIDANCE_SCALE_BY_FAMILY["diffusion"])
    assert all(abs(f) < 1 for f, on in zip(factors, guided) if on), factors


@pytest.mark.parametrize("w", [1.0, 2.0, 3.0, 5.0, 8.0])
def test_ddim_error_factor_last_six_steps_contract_from_one_to_eight(w):
    """Every one of the last 6 steps contracts for 1 <= w <= 8. Below w ~ 0.8 the pull is too weak to
    beat the schedule's own growth (w = 0.5: f = 1.009 at t = 40); at w = 10 it overshoots
    (t = 50: f = -1.095), where the measured distance stops shrinking (tests/policies/test_diffusion.py)."""
    assert all(abs(f) < 1 for f in _factors(w)[-6:])
    assert abs(_factors(10.0)[-6]) > 1
    assert _factors(0.5)[-6] > 1


def test_ddim_error_factor_first_steps_amplify():
    """The unguided first step of squaredcos_cap_v2 amplifies deviations (f = 2.09 at t = 90), and
    strong guidance there overshoots: |f| = 3.5 at w = 5 and 9.0 at w = 10 on the first step. Guiding
    all 10 steps at w >= 10 diverged in the measurements (the product of |f| is ~20)."""
    assert _factors(0.0)[0] == pytest.approx(2.087, abs=1e-3)
    assert all(f > 1 for f in _factors(0.0)[:-1])
    assert abs(_factors(5.0)[0]) > 3
    assert math.prod(abs(f) for f in _factors(10.0)) > 10
    assert math.prod(abs(f) for f in _factors(5.0)) < 1e-3


# --------------------------------------------------------------------------------------------
# guided_step_mask
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("n", "steps", "expected"),
    [
        (4, None, [True] * 4),
        (4, 2, [False, False, True, True]),
        (4, 0, [False] * 4),
        (4, 4, [True] * 4),
        (4, 9, [True] * 4),
        (1, 1, [True]),
    ],
)
def test_guided_step_mask(n, steps, expected):
    assert guided_step_mask(n, steps) == expected


def test_guided_step_mask_rejects_negative():
    with pytest.raises(ValueError, match="`guidance_steps` must be >= 0"):
        guided_step_mask(10, -1)


# --------------------------------------------------------------------------------------------
# flow guidance vs DDIM guidance at the same scale, on exact fields of a Gaussian action density
# --------------------------------------------------------------------------------------------
# Actions a ~ N(0, SIGMA^2 I) in normalised units (the shipped policies' candidate spread is of this
# order), reference z = 1 everywhere: both fields are exact (no network), and both policies' own guided
# samplers run on them (10 steps, the last 6 guided: the arms' default). "moved" = mean(sample) / z.
# Measured (N = 4096 chunk entries): DDIM w = 2 0.34, w = 5 0.54, w = 10 diverges (mean 2.2, std 1.2);
# flow (EVE rule) gamma = 2 0.10, 5 0.24, 7.5 0.35, 10 0.45, and it stays finite. So at the same
# scale flow guidance moves samples about a third as far; gamma ~ 7.5 matches DDIM's w = 2. Note also
# that guided DDIM at w = 2 collapses the samples' spread (std 1e-4), guided flow keeps it (0.059).
SIGMA, ROWS = 0.1, 256


class _GaussianEps(torch.nn.Module):
    """E[eps | x_t] for a ~ N(0, SIGMA^2): sqrt(1 - ab) x / (ab SIGMA^2 + 1 - ab)."""

    def __init__(self, alphas_cumprod: torch.Tensor) -> None:
        super().__init__()
        self.ab = alphas_cumprod

    def forward(self, x, t, cond):
        ab = self.ab[t.long()].reshape(-1, 1, 1).to(x.dtype)
        return (1 - ab).sqrt() * x / (ab * SIGMA**2 + 1 - ab)


class _GaussianVelocity(torch.nn.Module):
    """E[a - eps | x_tau] for a ~ N(0, SIGMA^2): (tau SIGMA^2 - (1 - tau)) x / ((1 - tau)^2 + tau^2 SIGMA^2)."""

    def forward(self, x, t, cond):
        tau = (t / 1000.0).reshape(-1, 1, 1).to(x.dtype)
        return (tau * SIGMA**2 - (1 - tau)) * x / ((1 - tau) ** 2 + tau**2 * SIGMA**2)


def _moved(policy_type: str, scale: float, guidance_steps: int | None = 6) -> tuple[float, float]:
    """(mean, std) of guided samples on the exact field, reference z = 1, in units of z."""
    from eve_gym.policies.configuration import PolicyConfig
    from eve_gym.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from eve_gym.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy

    cfg = PolicyConfig(policy_type=policy_type, obs_dim_raw=3, action_dim=4, down_dims=[8, 16])
    policy = (DiffusionPolicy if policy_type == "diffusion" else FlowMatchingPolicy)(cfg).eval()
    policy.net = (_GaussianEps(policy.infer_scheduler.alphas_cumprod) if policy_type == "diffusion"
                  else _GaussianVelocity())
    z = torch.ones(ROWS, cfg.chunk_size, cfg.action_dim)
    out = policy.guided_sample(torch.zeros(ROWS, 2, 3), z, guidance_scale=scale, guidance_steps=guidance_steps,
                               generator=torch.Generator().manual_seed(0))
    return float(out.actions.mean()), float(out.actions.std())


def test_exact_fields_sample_the_gaussian_unguided():
    """Unguided, both samplers give the density's mean; 10 steps under-disperse a narrow density
    alike (std 0.064 DDIM, 0.062 flow, of SIGMA = 0.1)."""
    for kind in ("diffusion", "flow_matching"):
        mean, std = _moved(kind, 0.0)
        assert abs(mean) < 0.01 and 0.5 * SIGMA < std < 1.1 * SIGMA, (kind, mean, std)


def test_flow_guidance_moves_about_a_third_as_far_as_ddim_at_the_same_scale():
    ddim, flow = _moved("diffusion", 2.0)[0], _moved("flow_matching", 2.0)[0]
    assert 0.25 < ddim < 0.45 and 0.05 < flow < 0.15, (ddim, flow)
    assert flow < 0.5 * ddim


def test_flow_guidance_scale_7p5_matches_ddim_scale_2():
    """The scale mapping the flow arms need (docs/diagnosis.md): gamma = 7.5 ~ DDIM w = 2."""
    ddim, flow = _moved("diffusion", 2.0)[0], _moved("flow_matching", 7.5)[0]
    assert flow == pytest.approx(ddim, rel=0.15), (ddim, flow)


def test_ddim_guidance_diverges_at_scale_10_where_flow_stays_bounded():
    ddim_mean, ddim_std = _moved("diffusion", 10.0)
    flow_mean, flow_std = _moved("flow_matching", 10.0)
    assert ddim_std > 0.3 and ddim_mean > 1.0, (ddim_mean, ddim_std)  # overshoots z: diverged
    assert 0.3 < flow_mean < 0.6 and flow_std < SIGMA, (flow_mean, flow_std)


# --------------------------------------------------------------------------------------------
# stochastic_flow_step
# --------------------------------------------------------------------------------------------


def test_stochastic_flow_step_without_mix_is_the_euler_step():
    g = torch.Generator().manual_seed(4)
    x, v, fresh = (torch.randn(3, 5, generator=g) for _ in range(3))
    torch.testing.assert_close(stochastic_flow_step(x, v, 0.3, 0.4, fresh, 0.0), x + 0.1 * v)


@pytest.mark.parametrize("mix", [0.3, 1.0])
def test_stochastic_flow_step_lands_on_the_interpolant_given_the_clean_action(mix):
    """With the exact field of one action a (v = (a - x) / (1 - tau)), x_tau = (1 - tau) eps + tau a
    steps to (1 - tau') eps' + tau' a with eps' ~ N(0, 1), for any mix."""
    g = torch.Generator().manual_seed(5)
    a, tau, tau_next = 0.7, 0.3, 0.5
    eps, fresh = torch.randn(20000, generator=g), torch.randn(20000, generator=g)
    x = (1 - tau) * eps + tau * a
    out = stochastic_flow_step(x, (a - x) / (1 - tau), tau, tau_next, fresh, mix)
    eps_next = (out - tau_next * a) / (1 - tau_next)
    assert abs(float(eps_next.mean())) < 0.03 and float(eps_next.std()) == pytest.approx(1.0, abs=0.03)
    assert float(torch.corrcoef(torch.stack([eps_next, eps]))[0, 1]) == pytest.approx(math.sqrt(1 - mix**2),
                                                                                        abs=0.03)


def test_stochastic_flow_step_rejects_mix_outside_unit_interval():
    with pytest.raises(ValueError, match="`mix` must be in"):
        stochastic_flow_step(torch.zeros(1), torch.zeros(1), 0.0, 0.1, torch.zeros(1), 1.5)
