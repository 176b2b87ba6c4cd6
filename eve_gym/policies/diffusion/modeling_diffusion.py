"""Diffusion Policy (Chi et al.) over action chunks, with EVE's guided reverse process.

Time convention: diffusers' timesteps count DOWN, t = num_train_timesteps - 1 is pure noise and
t = 0 the data; the loop below runs over ``scheduler.timesteps`` in that (descending) order.

Guidance (EVE Eq. 7): at a guided step the noise prediction becomes eps + w (a_t - z), where a_t
is the current noisy sample and z the reference, and is passed to ``scheduler.step`` unchanged.
Decisions (see ``eve_gym.ops.guidance``):
  * ``clip_sample`` is False, for nominal and guided sampling alike, so guidance scale 0 is bitwise
    the unguided path and guided samples are never saturated at +-1 (with clipping on, a pilot
    ended 7-13x *farther* from z than unguided samples);
  * ``guidance_steps = n`` guides the last n inference steps only; the first steps of the
    squaredcos schedule amplify deviations (``ddim_error_factor`` >> 1), which is where constant-w
    guidance diverged (w >= 10 over all 10 DDIM steps). The stable range is pinned in tests.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler

from eve_gym.ops.guidance import guided_epsilon, guided_step_mask
from eve_gym.policies.configuration import PolicyConfig
from eve_gym.policies.modeling import GenerativeChunkPolicy

__all__ = ["DiffusionPolicy"]


class DiffusionPolicy(GenerativeChunkPolicy, policy_type="diffusion"):
    """Epsilon-predicting DDPM (100 train steps, squaredcos_cap_v2), DDIM or DDPM at inference.

    Example:
        >>> cfg = PolicyConfig(obs_dim_raw=5, action_dim=2, action_low=[-1, -1], action_high=[1, 1],
        ...                    down_dims=[8, 16], num_inference_steps=3)
        >>> policy = DiffusionPolicy(cfg)
        >>> g = torch.Generator().manual_seed(0)
        >>> policy.sample(torch.zeros(3, 2, 5), 4, generator=g).shape
        torch.Size([3, 4, 16, 2])
    """

    def __init__(self, config: PolicyConfig, *args, **kwargs) -> None:
        super().__init__(config, *args, **kwargs)
        common = dict(num_train_timesteps=config.num_train_timesteps, beta_schedule=config.beta_schedule,
                      prediction_type=config.prediction_type, clip_sample=config.clip_sample)
        self.train_scheduler = DDPMScheduler(**common)
        self.infer_scheduler = (DDIMScheduler(**common, set_alpha_to_one=True) if config.scheduler == "ddim"
                                else DDPMScheduler(**common))

    def _deterministic_integrator(self) -> bool:
        return self.config.scheduler == "ddim"  # DDPM draws per-step noise from the generator

    def _integrate(self, cond, x, guidance, generator):
        sched = self.infer_scheduler
        sched.set_timesteps(self.config.num_inference_steps)
        timesteps = sched.timesteps
        guided = guided_step_mask(len(timesteps), guidance.steps if guidance else None)
        for i, t in enumerate(timesteps):
            eps = self.net(x, t.expand(x.shape[0]), cond)
            if guidance is not None and guided[i]:
                eps = guided_epsilon(eps, x, guidance.reference, guidance.scale, guidance.mask)
            kwargs = {"generator": generator} if isinstance(sched, DDPMScheduler) else {"eta": 0.0}
            x = sched.step(eps, t, x, **kwargs).prev_sample
        return x

    def compute_loss(self, obs_history, actions, generator=None):
        """Denoising loss on a batch: obs (N, O, D_raw), actions (N, H, A) in env units."""
        cond = self.encode_obs(obs_history)
        a = self.action_normalizer.normalize(actions.float())
        noise = torch.randn(a.shape, generator=generator, device=a.device)
        t = torch.randint(0, self.config.num_train_timesteps, (a.shape[0],), generator=generator,
                          device=a.device)
        noisy = self.train_scheduler.add_noise(a, noise, t)
        return F.mse_loss(self.net(noisy, t, cond), noise)
