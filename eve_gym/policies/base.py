"""The ChunkPolicy protocol: what a frozen generative policy must offer to be steered by eve_gym."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch

__all__ = ["ChunkPolicy", "GuidedSampleOutput", "PolicyMetadata"]


@dataclass(frozen=True)
class PolicyMetadata:
    """Static facts about a policy that the wrappers and verifiers need.

    Attributes:
        chunk_size: H, rows in a predicted chunk.
        n_action_steps: rows executed per replan.
        n_obs_steps: O, observations the policy conditions on.
        action_offset: index of the first executed row (``n_obs_steps - 1`` for Diffusion Policy,
            whose chunk starts at the oldest conditioning observation).
        action_dim: A.
        obs_dim: D, after the policy's own observation transform.
        control_mode: ManiSkill controller the actions are for, e.g. ``"pd_ee_delta_pos"``.
        env_id: the task the policy was trained on.
        action_low, action_high: per-dimension bounds of executed actions.
        gripper_index: action dimension of the gripper command, or None.
    """

    chunk_size: int
    n_action_steps: int
    n_obs_steps: int
    action_offset: int
    action_dim: int
    obs_dim: int
    control_mode: str
    env_id: str
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    gripper_index: int | None = -1


@dataclass
class GuidedSampleOutput:
    """Result of :meth:`ChunkPolicy.guided_sample`.

    Attributes:
        actions: (B, H, A) float32, the guided chunk in env action units (not clipped).
        max_abs: (B,) float32, largest |value| of the guided sample in normalised units; values far
            above 1 mean guidance diverged (silent once the env clips actions).

    The distance to the reference is measured where it is used (``GuidedIncorporation``,
    ``eve_gym.ops.incorporation.masked_rms``), for every incorporation method alike.
    """

    actions: torch.Tensor
    max_abs: torch.Tensor


@runtime_checkable
class ChunkPolicy(Protocol):
    """A generative policy that samples action chunks in one batched call.

    ``obs_history`` is (B, O, D_raw) float32, the env's flat state observations, oldest first.
    Chunks are returned in env action units, (B, K, H, A) float32.
    """

    metadata: PolicyMetadata

    def sample(self, obs_history: torch.Tensor, num_samples: int, *,
               generator: torch.Generator | None = None,
               noise: torch.Tensor | None = None) -> torch.Tensor:
        """Samples K chunks per env: (B, K, H, A)."""
        ...

    def guided_sample(self, obs_history: torch.Tensor, reference: torch.Tensor, *,
                      guidance_scale: float, guidance_steps: int | None = None,
                      mask: torch.Tensor | None = None,
                      generator: torch.Generator | None = None,
                      noise: torch.Tensor | None = None) -> GuidedSampleOutput:
        """Samples one chunk per env guided toward ``reference`` (B, H, A)."""
        ...
