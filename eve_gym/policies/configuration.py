"""Configuration shared by the project's generative chunk policies (imports nothing heavy)."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = ["DEFAULT_GUIDANCE_SCALE", "GUIDANCE_SCALE_BY_FAMILY", "PolicyConfig", "load_config"]

#: The guidance scale each policy family is steered at when neither the user nor the checkpoint's card names
#: one (``eve_gym.policies.cards.guidance_scale_of``). Flow guidance moves the sample about a third as far as
#: DDIM guidance at equal scale (docs/diagnosis.md), so the flow family's scale is the one its committed
#: results were measured at (7.5), and the diffusion family's the DDIM default every diffusion result used (2).
#: Shipped cards carry the same number as ``"guidance_scale"``; a card's value wins over its family's.
GUIDANCE_SCALE_BY_FAMILY: dict[str, float] = {"diffusion": 2.0, "flow_matching": 7.5}

#: The scale of a policy with no card value and no known family (an SB3 agent, a scripted expert, a fake).
DEFAULT_GUIDANCE_SCALE = 2.0


@dataclass
class PolicyConfig:
    """Everything needed to rebuild a policy from ``config.json`` + ``model.safetensors``.

    Attributes:
        policy_type: "diffusion" or "flow_matching".
        env_id, control_mode: what the policy was trained on.
        obs_dim_raw: size of the env's flat state observation.
        obs_keep: indices of the raw observation the policy sees (joint velocities dropped).
        obs_dim: len(obs_keep).
        action_dim: A. action_low / action_high: executed action bounds.
        n_obs_steps, chunk_size, n_action_steps: O, H and executed rows per replan.
        down_dims, step_embed_dim, kernel_size, n_groups: UNet size.
        num_train_timesteps, beta_schedule, prediction_type, clip_sample: diffusion training set-up.
        scheduler: "ddim" or "ddpm" at inference; num_inference_steps: denoising steps at inference
            (flow: Euler steps).
        gripper_index: action dim of the gripper, or None.
        obs_min_range, action_min_range: floors of the min-max ranges.
    """

    policy_type: Literal["diffusion", "flow_matching"] = "diffusion"
    env_id: str = "PickCube-v1"
    control_mode: str = "pd_ee_delta_pos"
    obs_dim_raw: int = 42
    obs_keep: list[int] = field(default_factory=list)
    action_dim: int = 4
    action_low: list[float] = field(default_factory=lambda: [-1.0] * 4)
    action_high: list[float] = field(default_factory=lambda: [1.0] * 4)
    n_obs_steps: int = 2
    chunk_size: int = 16
    n_action_steps: int = 8
    down_dims: list[int] = field(default_factory=lambda: [32, 64, 128])
    step_embed_dim: int = 64
    kernel_size: int = 5
    n_groups: int = 8
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    clip_sample: bool = False
    scheduler: Literal["ddim", "ddpm"] = "ddim"
    num_inference_steps: int = 10
    gripper_index: int | None = -1
    obs_min_range: float = 0.05
    action_min_range: float = 0.05

    def __post_init__(self) -> None:
        if self.policy_type not in ("diffusion", "flow_matching"):
            raise ValueError(f"`policy_type` must be 'diffusion' or 'flow_matching', got {self.policy_type!r}")
        for name in ("n_obs_steps", "chunk_size", "n_action_steps", "num_inference_steps", "action_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"`{name}` must be >= 1, got {getattr(self, name)}")
        if self.n_obs_steps - 1 + self.n_action_steps > self.chunk_size:
            raise ValueError("`n_obs_steps - 1 + n_action_steps` must be <= `chunk_size`, got "
                             f"{self.n_obs_steps} - 1 + {self.n_action_steps} > {self.chunk_size}")
        if self.chunk_size % (2 ** (len(self.down_dims) - 1)):
            raise ValueError(f"`chunk_size` {self.chunk_size} must be divisible by "
                             f"2**(len(down_dims)-1) = {2 ** (len(self.down_dims) - 1)}")
        if self.scheduler not in ("ddim", "ddpm"):
            raise ValueError(f"`scheduler` must be 'ddim' or 'ddpm', got {self.scheduler!r}")

    @property
    def obs_dim(self) -> int:
        return len(self.obs_keep) if self.obs_keep else self.obs_dim_raw

    @property
    def action_offset(self) -> int:
        return self.n_obs_steps - 1

    def to_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(dataclasses.asdict(self), indent=2))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown policy config fields: {sorted(unknown)}")
        return cls(**d)


def load_config(path: str | Path) -> PolicyConfig:
    """Reads a ``config.json``; raises ValueError naming the file on bad content."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"policy config not found: {path}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None
    try:
        return PolicyConfig.from_dict(data)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: {e}") from None
