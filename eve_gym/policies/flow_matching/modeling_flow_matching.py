"""Flow-matching chunk policy (pi0-style velocity prediction) with EVE and RTC guidance.

Time convention: flow time tau runs from 0 (Gaussian noise) to 1 (data), as in the EVE paper and
Real-Time Chunking: x_tau = (1 - tau) noise + tau action, the network predicts the velocity
action - noise, and inference integrates n Euler steps A <- A + (1/n) v(A, tau). (openpi and
LeRobot run the other way, from 1 to 0; convert at the edges if you import their checkpoints.)

Guidance (``guidance_mode``):
  * ``"eve"`` (default): the paper's Jacobian-free rule v' = v - gamma (1 - tau)(A1 - A_ref) with
    A1 = A_tau + (1 - tau) v (``eve_gym.ops.guidance.guided_velocity``);
  * ``"rtc"``: Real-Time Chunking's rule, the vector-Jacobian product of A1 wrt A_tau applied to
    (A_ref - A1), weighted by min(w(tau), beta_max) and multiplied by ``guidance_scale``.

Stochastic sampling (off by default, ``policy.set_sampling``; see ``SamplingOptions``): an initial
noise ``temperature`` and, at the first ``mix_steps`` Euler steps, a re-drawn noise estimate
(``eve_gym.ops.guidance.stochastic_flow_step``), for candidates 1..K-1 only unless
``keep_nominal=False``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from eve_gym.ops.guidance import guided_step_mask, guided_velocity, rtc_guidance_weight, stochastic_flow_step
from eve_gym.policies.configuration import PolicyConfig
from eve_gym.policies.modeling import GenerativeChunkPolicy, Guidance, StochasticSteps

__all__ = ["FlowMatchingPolicy"]

TIME_SCALE = 1000.0  # tau in [0, 1] is embedded as tau * 1000, the range the step embedding was built for


class FlowMatchingPolicy(GenerativeChunkPolicy, policy_type="flow_matching"):
    """Velocity-predicting policy integrated with ``num_inference_steps`` Euler steps.

    Example:
        >>> cfg = PolicyConfig(policy_type="flow_matching", obs_dim_raw=5, action_dim=2,
        ...                    action_low=[-1, -1], action_high=[1, 1], down_dims=[8, 16])
        >>> FlowMatchingPolicy(cfg).sample(torch.zeros(1, 2, 5), 3).shape
        torch.Size([1, 3, 16, 2])
    """

    guidance_mode: str = "eve"
    rtc_beta_max: float = 5.0
    supports_mix = True

    def __init__(self, config: PolicyConfig, *args, **kwargs) -> None:
        super().__init__(config, *args, **kwargs)

    def _deterministic_integrator(self) -> bool:
        return True  # Euler; only the `mix` option draws more noise (GenerativeChunkPolicy.noise_only)

    def _integrate(self, cond, x, guidance, generator, stochastic: StochasticSteps | None = None):
        n = self.config.num_inference_steps
        guided = guided_step_mask(n, guidance.steps if guidance else None)
        dt = 1.0 / n
        for i in range(n):
            tau = i * dt
            t_in = torch.full((x.shape[0],), tau * TIME_SCALE, device=x.device)
            if guidance is not None and guided[i] and guidance.scale != 0 and self.guidance_mode == "rtc":
                v = self._rtc_velocity(cond, x, tau, t_in, guidance)
            else:
                v = self.net(x, t_in, cond)
                if guidance is not None and guided[i]:
                    v = guided_velocity(v, x, tau, guidance.reference, guidance.scale, guidance.mask)
            if stochastic is not None and i < stochastic.steps:
                g = stochastic.generator
                xi = torch.randn(x.shape, generator=g, device=g.device if g is not None else x.device).to(x.device)
                step = stochastic_flow_step(x, v, tau, tau + dt, xi, stochastic.mix)
                x = torch.where(stochastic.rows[:, None, None], step, x + dt * v)
            else:
                x = x + dt * v
        return x

    def _rtc_velocity(self, cond, x, tau, t_in, guidance: Guidance):
        z, scale, mask = guidance.reference, guidance.scale, guidance.mask
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            v = self.net(xg, t_in, cond)
            clean = xg + (1 - tau) * v
            err = z - clean
            if mask is not None:
                err = err * mask
            (corr,) = torch.autograd.grad(clean, xg, grad_outputs=err.detach())
        return v.detach() + scale * rtc_guidance_weight(tau, self.rtc_beta_max) * corr

    def compute_loss(self, obs_history, actions, generator=None):
        """Flow-matching loss: obs (N, O, D_raw), actions (N, H, A) env units."""
        cond = self.encode_obs(obs_history)
        a = self.action_normalizer.normalize(actions.float())
        noise = torch.randn(a.shape, generator=generator, device=a.device)
        tau = torch.rand((a.shape[0], 1, 1), generator=generator, device=a.device)
        x = (1 - tau) * noise + tau * a
        return F.mse_loss(self.net(x, tau.reshape(-1) * TIME_SCALE, cond), a - noise)
