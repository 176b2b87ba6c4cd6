"""Guidance maths for steering a frozen denoiser toward a reference chunk (EVE, Sec. 3.3 and App. D).

Conventions:
    * Diffusion: diffusers' timesteps count *down* (t = T-1 is noise). The EVE guidance weight is
      called ``guidance_scale`` (the paper's beta_k) and is unrelated to the scheduler's ``betas``.
    * Flow matching: flow time ``tau`` runs from 0 (noise) to 1 (data), as in the EVE paper and RTC:
      x_tau = (1 - tau) * noise + tau * action, velocity target = action - noise.

All functions are pure and batched over leading dimensions.
"""
from __future__ import annotations

import math

import torch

__all__ = [
    "guided_epsilon",
    "guided_velocity",
    "rtc_guidance_weight",
    "ddim_error_factor",
    "guided_step_mask",
    "stochastic_flow_step",
]


def guided_epsilon(eps: torch.Tensor, sample: torch.Tensor, reference: torch.Tensor,
                   guidance_scale: float, mask: torch.Tensor | None = None) -> torch.Tensor:
    """EVE's guided noise prediction eps' = eps + w * (a_k - z)  (paper Eq. 7-9).

    ``a_k - z`` is the gradient of 1/2 ||a_k - z||^2 at the current noisy sample a_k; passing eps'
    to ``scheduler.step`` pulls the sample toward z. ``mask`` (broadcastable, bool) limits guidance
    to the entries the reference defines. With ``guidance_scale == 0`` the input is returned
    unchanged (the very same tensor), so the unguided path is reproduced bitwise.

    Example:
        >>> e = guided_epsilon(torch.zeros(2), torch.tensor([1.0, 1.0]), torch.zeros(2), 0.5)
        >>> e
        tensor([0.5000, 0.5000])
    """
    if guidance_scale == 0:
        return eps
    grad = sample - reference
    if mask is not None:
        grad = grad * mask
    return eps + guidance_scale * grad


def guided_velocity(v: torch.Tensor, sample: torch.Tensor, tau: float | torch.Tensor,
                    reference: torch.Tensor, guidance_scale: float,
                    mask: torch.Tensor | None = None) -> torch.Tensor:
    """EVE's Jacobian-free flow guidance (paper App. D, Eq. 12-14), tau in [0, 1], 1 = data.

    1. clean estimate  A1 = A_tau + (1 - tau) v
    2. gradient        dL/dv = (1 - tau) (A1 - A_ref)   for L = 1/2 ||A1 - A_ref||^2
    3. guided velocity v' = v - gamma dL/dv

    Example:
        >>> guided_velocity(torch.zeros(1), torch.zeros(1), 0.5, torch.ones(1), 2.0)
        tensor([1.])
    """
    if guidance_scale == 0:
        return v
    clean = sample + (1 - tau) * v
    grad = (1 - tau) * (clean - reference)
    if mask is not None:
        grad = grad * mask
    return v - guidance_scale * grad


def rtc_guidance_weight(tau: float, beta_max: float = 5.0) -> float:
    """Real-Time Chunking's guidance weight min(((1-t)/t)(t^2+(1-t)^2)/(1-t)^2, beta_max).

    Equals (t^2 + (1-t)^2) / (t (1-t)), clipped; t = 0 or 1 give ``beta_max``.

    Example:
        >>> round(rtc_guidance_weight(0.5), 3), rtc_guidance_weight(0.0)
        (2.0, 5.0)
    """
    if tau <= 0.0 or tau >= 1.0:
        return beta_max
    w = (tau**2 + (1 - tau) ** 2) / (tau * (1 - tau))
    return float(min(w, beta_max)) if math.isfinite(w) else beta_max


def ddim_error_factor(alpha_bar_t: float, alpha_bar_prev: float, guidance_scale: float) -> float:
    """Linearised factor multiplying the deviation (a_k - z) in one guided DDIM step (eta = 0).

    f = sqrt(ab') / sqrt(ab) + w (sqrt(1 - ab') - sqrt(ab') sqrt(1 - ab) / sqrt(ab)).
    |f| < 1 on every guided step means the guided sample converges toward z; a single step with
    |f| >> 1 (the first steps of a cosine schedule, where ab ~ 0) is where constant-w guidance
    diverges.

    Example:
        >>> round(ddim_error_factor(0.5, 0.9, 0.0), 4)
        1.3416
    """
    sa, sp = math.sqrt(alpha_bar_t), math.sqrt(alpha_bar_prev)
    return sp / sa + guidance_scale * (math.sqrt(1 - alpha_bar_prev) - sp * math.sqrt(1 - alpha_bar_t) / sa)


def guided_step_mask(num_steps: int, guidance_steps: int | None) -> list[bool]:
    """Which of ``num_steps`` denoising steps (in execution order) are guided.

    ``guidance_steps = None`` guides every step; ``n`` guides the *last* n steps (closest to the data),
    our reading of the paper's "Guidance Steps" column: on the first steps of a cosine schedule the
    guidance term is multiplied by 1/sqrt(alpha_t) (~30 at t = 99 of 100 DDPM steps), so strong
    constant guidance there overshoots; they are left unguided.

    Example:
        >>> guided_step_mask(4, 2)
        [False, False, True, True]
    """
    if guidance_steps is None:
        return [True] * num_steps
    if guidance_steps < 0:
        raise ValueError(f"`guidance_steps` must be >= 0 or None, got {guidance_steps}")
    n = min(guidance_steps, num_steps)
    return [False] * (num_steps - n) + [True] * n


def stochastic_flow_step(sample: torch.Tensor, v: torch.Tensor, tau: float, tau_next: float,
                         fresh: torch.Tensor, mix: float) -> torch.Tensor:
    """One flow step from ``tau`` to ``tau_next`` with part of the noise estimate re-drawn.

    With x_tau = (1 - tau) eps + tau a and v = a - eps, the clean and noise estimates are
    a_hat = x + (1 - tau) v and eps_hat = x - tau v. The noise estimate is re-drawn as
    eps' = sqrt(1 - mix^2) eps_hat + mix * fresh (``fresh ~ N(0, I)``, unit variance kept) and
    the step lands on x' = (1 - tau_next) eps' + tau_next a_hat. ``mix = 0`` is exactly the Euler
    step x + (tau_next - tau) v; ``mix = 1`` re-noises a_hat with fresh noise. Given the true clean
    action (a_hat = a, eps_hat = eps), x' is exactly on the interpolant at ``tau_next`` for any mix:
    the flow analogue of DDIM's eta, a different path through the same field.

    Example:
        >>> x, v = torch.tensor([0.5]), torch.tensor([1.0])
        >>> stochastic_flow_step(x, v, 0.2, 0.3, torch.tensor([9.0]), 0.0)
        tensor([0.6000])
    """
    if not 0.0 <= mix <= 1.0:
        raise ValueError(f"`mix` must be in [0, 1], got {mix}")
    clean = sample + (1 - tau) * v
    noise = sample - tau * v
    if mix > 0:
        noise = math.sqrt(1 - mix * mix) * noise + mix * fresh
    return (1 - tau_next) * noise + tau_next * clean
