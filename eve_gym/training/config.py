"""``eve-train``'s settings: :class:`TrainConfig` (every field a flag) and the checks made before any work.

It imports no torch, simulator or training stack, so ``eve-train --help`` and a refused setting cost little; the
training loop (:func:`eve_gym.training.train.train`) imports this module.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from eve_gym.tasks.simpler_ids import SIMPLER_IDS, pixel_id

__all__ = ["TrainConfig", "check_config", "check_encoder_options", "eval_env_id"]


@dataclass
class TrainConfig:
    """Training run settings (every field is a CLI flag)."""

    env_id: str = "PickCube-v1"
    """ManiSkill task to train on."""
    control_mode: str = "pd_ee_delta_pos"
    """Controller of the demos and of the policy (pd_ee_delta_pos trains far better than delta_pose here)."""
    policy_type: Literal["diffusion", "flow_matching"] = "diffusion"
    obs_mode: Literal["state", "rgb"] = "state"
    """``rgb``: a pixel-conditioned policy (``eve_gym.policies.vision``) on ``eve-demos --obs-mode rgb`` demos of a
    SimplerEnv-style task (policy camera + proprioception), evaluated on the task's ``...Pixels-v1`` id."""
    encoder_channels: int = 16
    """(rgb) width of the image encoder's first conv layers (SpatialSoftmaxEncoder ``channels``)."""
    image_shift: int = 4
    """(rgb) random-shift augmentation: each training window's images move by up to this many pixels
    (``eve_gym.policies.vision.random_shift``; 0 = none)."""
    init_encoder: str | None = None
    """(rgb) start the image encoder from this pixel checkpoint's encoder (same camera layout and encoder size), e.g.
    the flow variant's, instead of from random weights; the denoiser always starts fresh."""
    freeze_encoder: bool = False
    """(rgb, with ``init_encoder``) keep the started encoder fixed: only the denoiser is trained."""
    demos_dir: str = "demos"
    """Where eve-demos wrote the converted demos."""
    num_demos: int | None = None
    """Use at most this many demos (None = all)."""
    iterations: int = 6000
    batch_size: int = 256
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    ema_power: float = 0.75
    down_dims: list[int] = field(default_factory=lambda: [32, 64, 128])
    n_obs_steps: int = 2
    chunk_size: int = 16
    n_action_steps: int = 8
    num_inference_steps: int = 10
    drop_qvel: bool = True
    """Drop joint velocities from the observation (34% vs 60% success at 2.5k iterations in a pilot)."""
    max_episode_steps: int = 150
    """Evaluation horizon (registered limits are shorter than the demos)."""
    eval_every: int = 1000
    eval_episodes: int = 20
    eval_seed: int = 10_000
    final_eval_episodes: int = 100
    final_eval_seed: int = 1000
    seed: int = 0
    num_threads: int = 2
    out: str = "runs/train/PickCube-v1-diffusion"


def eval_env_id(cfg: TrainConfig) -> str:
    """The env a trained policy is evaluated on: the task itself, or its flat-pixel id for ``obs_mode="rgb"``."""
    if cfg.obs_mode == "state":
        return cfg.env_id

    if cfg.env_id not in SIMPLER_IDS:
        raise ValueError(f"obs_mode='rgb' trains on SimplerEnv-style tasks {list(SIMPLER_IDS)}, got {cfg.env_id!r}")
    return pixel_id(cfg.env_id)


def check_encoder_options(cfg: TrainConfig) -> None:
    """Raises ValueError on ``init_encoder`` / ``freeze_encoder`` settings that cannot apply (before any work)."""
    if cfg.freeze_encoder and not cfg.init_encoder:
        raise ValueError("`freeze_encoder` keeps a started encoder fixed; it needs `init_encoder` (a random "
                         "encoder would stay random)")
    if cfg.init_encoder is None:
        return
    if cfg.obs_mode != "rgb":
        raise ValueError(f"`init_encoder` starts a pixel policy's image encoder; obs_mode is {cfg.obs_mode!r}")
    if not Path(cfg.init_encoder, "vision.json").is_file():
        raise ValueError(f"`init_encoder` {cfg.init_encoder} is not a pixel checkpoint (no vision.json)")


def check_config(cfg: TrainConfig) -> None:
    """Raises ValueError on settings that cannot train, before anything is read or written (eve-train prints it)."""
    check_encoder_options(cfg)
    eval_env_id(cfg)
