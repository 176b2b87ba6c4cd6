"""The SimplerEnv-style tasks' scripted expert as a chunk policy: ``load_policy("scripted:<task id>")``."""

from __future__ import annotations

import numpy as np
import torch

from eve_gym.policies.base import GuidedSampleOutput, PolicyMetadata
from eve_gym.tasks.simpler_expert import GAIN_M_PER_STEP, expert_action
from eve_gym.tasks.simpler_scene import _CLASSES

__all__ = ["ScriptedChunkPolicy", "scripted_policy"]


class ScriptedChunkPolicy:
    """The scripted expert as a :class:`~eve_gym.policies.base.ChunkPolicy` over the 42-D state obs.

    Reads tcp, object, place point and ``is_grasped`` from the newest observation, rolls the expert
    forward ``chunk_size`` rows on a kinematic model (the TCP moves :data:`GAIN_M_PER_STEP` per unit
    command). Candidate 0 is the expert's chunk; candidates 1..K-1 add N(0, ``noise_std``) to the
    motion dims (so a monitor and the verifiers have a spread to look at). Not a generative model:
    ``guided_sample`` moves the expert's chunk toward the reference by ``w / (1 + w)``.
    Loaded by ``eve_gym.load_policy("scripted:<task id>")``.
    """

    def __init__(self, env_id: str, *, chunk_size: int = 8, n_action_steps: int = 4, noise_std: float = 0.2) -> None:
        if env_id not in _CLASSES:
            raise KeyError(f"no scripted expert for {env_id!r}; known: {sorted(_CLASSES)}")
        cls = _CLASSES[env_id]
        self.half, self.clearance, self.noise_std = float(cls.source_half), float(cls.clearance), float(noise_std)
        self.metadata = PolicyMetadata(
            chunk_size=chunk_size,
            n_action_steps=n_action_steps,
            n_obs_steps=1,
            action_offset=0,
            action_dim=4,
            obs_dim=42,
            control_mode="pd_ee_delta_pos",
            env_id=env_id,
            action_low=(-1.0,) * 4,
            action_high=(1.0,) * 4,
            gripper_index=-1,
        )
        self.card = {"type": "scripted", "env_id": env_id}
        self.checkpoint_dir = None

    def set_sampling(self, **options) -> None:
        raise ValueError(f"the scripted expert has no sampling options, got {sorted(options)}")

    def _chunk(self, obs: np.ndarray) -> np.ndarray:
        grasped, tcp, place, obj = obs[18] > 0.5, obs[19:22].copy(), obs[26:29], obs[29:32]
        rows = []
        for _ in range(self.metadata.chunk_size):
            a, _ = expert_action(tcp, obj, place, grasped, self.half, self.clearance)
            rows.append(a)
            tcp = tcp + GAIN_M_PER_STEP * a[:3]
            if grasped:
                obj = obj + GAIN_M_PER_STEP * a[:3]
        return np.stack(rows)

    def sample(self, obs_history: torch.Tensor, num_samples: int = 1, *, generator=None, noise=None) -> torch.Tensor:
        obs = torch.as_tensor(obs_history).float()
        if obs.ndim != 3 or obs.shape[-1] != 42:
            raise ValueError(f"`obs_history` must be (B, O, 42) state observations, got {tuple(obs.shape)}")
        base = torch.as_tensor(np.stack([self._chunk(o[-1].numpy()) for o in obs]))  # (B, H, 4)
        out = base[:, None].repeat(1, num_samples, 1, 1)
        if num_samples > 1 and self.noise_std > 0:
            eps = torch.randn(out[:, 1:, :, :3].shape, generator=generator) * self.noise_std
            out[:, 1:, :, :3] = (out[:, 1:, :, :3] + eps).clamp(-1, 1)
        return out.float()

    def guided_sample(
        self,
        obs_history,
        reference,
        *,
        guidance_scale: float,
        guidance_steps=None,
        mask=None,
        generator=None,
        noise=None,
    ):
        nominal = self.sample(obs_history, 1)[:, 0]
        ref = torch.as_tensor(reference).float()
        w = float(guidance_scale) / (1.0 + float(guidance_scale))
        m = torch.ones_like(ref) if mask is None else torch.as_tensor(mask).float()
        actions = nominal + w * m * (ref - nominal)
        return GuidedSampleOutput(actions=actions, max_abs=actions.abs().amax(dim=(1, 2)))


def scripted_policy(env_id: str, **kwargs) -> ScriptedChunkPolicy:
    """``load_policy("scripted:<env id>")``: the scripted expert of a SimplerEnv-style task."""
    return ScriptedChunkPolicy(env_id.partition("@")[0], **kwargs)
