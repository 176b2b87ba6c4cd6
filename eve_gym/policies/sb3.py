"""Adapts a Stable-Baselines3 Gaussian policy (PPO, A2C, SAC) to the ChunkPolicy protocol."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from safetensors.torch import load_file, save_file
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.distributions import (
    DiagGaussianDistribution,
    Distribution,
    SquashedDiagGaussianDistribution,
)

from eve_gym.policies.base import PolicyMetadata
from eve_gym.policies.cards import weights_sha256

__all__ = ["SB3ChunkPolicy", "load_sb3_checkpoint", "load_sb3_policy", "save_sb3_checkpoint"]

MODES = ("hold", "iid")


class SB3ChunkPolicy:
    """Candidate chunks drawn from an SB3 policy's action distribution at the newest observation.

    An SB3 policy maps one observation to one action distribution. Each :meth:`sample` call runs the
    policy network once, on the newest observation of every env repeated K times (B * K rows), and
    builds (B, K, H, A) chunks from it: ``mode="hold"`` draws one action per candidate and holds it
    for all H rows; ``mode="iid"`` draws every row independently (H * K draws per env). Neither mode
    looks ahead: rows after the first are what the policy would do if the observation did not
    change, so keep ``n_action_steps`` small when the task moves quickly.

    Randomness: SB3's ``Distribution.sample()`` draws from torch's global RNG, which would make
    candidates depend on everything else that touches it. This adapter instead reads the Gaussian's
    parameters (``dist.distribution.mean`` / ``.stddev`` of ``DiagGaussianDistribution``, and of
    ``SquashedDiagGaussianDistribution`` followed by tanh, as SB3 does) and draws the standard normal
    ``eps`` itself, from ``noise`` or ``torch.randn(generator=generator)``: the global RNG is never
    used, and a generator in the same state replays the same chunks exactly. The noise is always
    (B, K, H, A); ``"hold"`` uses its first row.

    Actions follow SB3's ``predict``: squashed policies (SAC) are rescaled from [-1, 1] to the
    model's action space, others (PPO, A2C) are clipped to it. Observations are passed as they come
    (apply ``VecNormalize`` statistics before, if the model was trained with them).

    There is no ``guided_sample``: an SB3 policy has no denoiser to guide, so
    ``GuidedIncorporation(method="guided")`` rejects it with a TypeError; "average", "override" and
    "select" work. gSDE policies (``use_sde=True``, whose noise is a sampled matrix), deterministic
    actors (TD3, DDPG) and non-Box spaces are rejected at construction.

    Example:
        >>> from stable_baselines3 import PPO
        >>> model = PPO("MlpPolicy", "Pendulum-v1", n_steps=64, batch_size=64, seed=0, device="cpu")
        >>> policy = SB3ChunkPolicy(model, chunk_size=4, n_action_steps=2, control_mode="default",
        ...                         env_id="Pendulum-v1")
        >>> policy.sample(torch.zeros(2, 1, 3), 5, generator=torch.Generator().manual_seed(0)).shape
        torch.Size([2, 5, 4, 1])
        >>> policy.metadata.action_high
        (2.0,)

    Change logs:
        v0.1.0: added.
    """

    def __init__(
        self,
        model: BaseAlgorithm,
        *,
        chunk_size: int = 16,
        n_action_steps: int = 8,
        mode: Literal["hold", "iid"] = "hold",
        control_mode: str,
        env_id: str,
        action_low: tuple[float, ...] | list[float] | None = None,
        action_high: tuple[float, ...] | list[float] | None = None,
        gripper_index: int | None = -1,
    ) -> None:
        """Wraps a trained SB3 model.

        Args:
            model: a PPO, A2C or SAC model (any ``BaseAlgorithm`` whose policy yields a diagonal
                Gaussian, squashed or not) with Box observation and action spaces.
            chunk_size: H, rows per candidate chunk.
            n_action_steps: rows executed per replan (<= ``chunk_size``).
            mode: "hold" repeats one sampled action over the chunk; "iid" samples every row.
            control_mode: the ManiSkill controller the model's actions are for.
            env_id: the task the model was trained on.
            action_low, action_high: executed action bounds reported in ``metadata`` (default: the
                model's action space).
            gripper_index: action dimension of the gripper command, or None.
        """
        if chunk_size < 1:
            raise ValueError(f"`chunk_size` must be >= 1, got {chunk_size}")
        if not 1 <= n_action_steps <= chunk_size:
            raise ValueError(
                f"`n_action_steps` must be in [1, chunk_size={chunk_size}], got {n_action_steps}"
            )
        if mode not in MODES:
            raise ValueError(f"`mode` must be one of {MODES}, got {mode!r}")
        if not isinstance(model, BaseAlgorithm):
            raise TypeError(f"`model` must be a stable_baselines3 BaseAlgorithm, got {type(model).__name__}")
        act_space, obs_space = model.action_space, model.observation_space
        if not isinstance(act_space, spaces.Box) or not isinstance(obs_space, spaces.Box):
            raise TypeError(
                f"`model` needs Box observation and action spaces, got {type(obs_space).__name__} "
                f"and {type(act_space).__name__}"
            )
        if getattr(model.policy, "use_sde", False) or getattr(
            getattr(model.policy, "actor", None), "use_sde", False
        ):
            raise TypeError(
                "gSDE policies (use_sde=True) are not supported: their noise is a sampled matrix "
                "drawn from torch's global RNG"
            )
        if not (
            hasattr(model.policy, "get_distribution")
            or hasattr(getattr(model.policy, "actor", None), "get_action_dist_params")
        ):
            raise TypeError(
                f"{type(model).__name__} has a deterministic actor (no action distribution to sample)"
            )
        self.model, self.mode = model, mode
        self.obs_shape = tuple(obs_space.shape)
        a = int(np.prod(act_space.shape))
        low = tuple(float(x) for x in (act_space.low.ravel() if action_low is None else action_low))
        high = tuple(float(x) for x in (act_space.high.ravel() if action_high is None else action_high))
        if len(low) != a or len(high) != a:
            raise ValueError(
                f"`action_low`/`action_high` must have {a} entries, got {len(low)} and {len(high)}"
            )
        self._space_low = torch.as_tensor(act_space.low.ravel(), dtype=torch.float32)
        self._space_high = torch.as_tensor(act_space.high.ravel(), dtype=torch.float32)
        self.metadata = PolicyMetadata(
            chunk_size=chunk_size,
            n_action_steps=n_action_steps,
            n_obs_steps=1,
            action_offset=0,
            action_dim=a,
            obs_dim=int(np.prod(self.obs_shape)),
            control_mode=control_mode,
            env_id=env_id,
            action_low=low,
            action_high=high,
            gripper_index=gripper_index,
        )

    @torch.no_grad()
    def sample(
        self,
        obs_history: torch.Tensor,
        num_samples: int = 1,
        *,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """K chunks per env from one batched forward pass of the SB3 policy.

        Args:
            obs_history: (B, O, D) float, oldest first; only the newest observation is used.
            num_samples: K.
            generator: draws the standard normal noise (torch's global RNG is never used).
            noise: (B, K, H, A) standard normal noise; overrides ``generator``.

        Returns:
            (B, K, H, A) float32 chunks in env action units, on ``obs_history``'s device.
        """
        if num_samples < 1:
            raise ValueError(f"`num_samples` must be >= 1, got {num_samples}")
        if obs_history.ndim != 3:
            raise ValueError(f"`obs_history` must be (B, O, D), got {tuple(obs_history.shape)}")
        b, k = obs_history.shape[0], num_samples
        h, a = self.metadata.chunk_size, self.metadata.action_dim
        eps = self._noise((b, k, h, a), noise, generator, obs_history.device)
        device = self.model.device
        obs = obs_history[:, -1].reshape(b, *self.obs_shape).to(device=device, dtype=torch.float32)
        dist = self._distribution(obs.repeat_interleave(k, dim=0))
        mean = dist.distribution.mean.reshape(b, k, 1, a)
        std = dist.distribution.stddev.reshape(b, k, 1, a)
        eps = eps.to(device)
        if self.mode == "hold":
            eps = eps[:, :, :1]
        actions = (mean + std * eps).expand(b, k, h, a)
        low, high = self._space_low.to(device), self._space_high.to(device)
        if isinstance(dist, SquashedDiagGaussianDistribution):
            actions = low + 0.5 * (torch.tanh(actions) + 1.0) * (high - low)  # SB3's unscale_action
        else:
            actions = torch.clamp(actions, low, high)
        return actions.to(device=obs_history.device, dtype=torch.float32).contiguous()

    def _distribution(self, obs: torch.Tensor) -> Distribution:
        policy = self.model.policy
        if hasattr(policy, "get_distribution"):  # ActorCriticPolicy: PPO, A2C
            dist = policy.get_distribution(obs)
        else:  # SACPolicy keeps its distribution on the actor
            mean, log_std, kwargs = policy.actor.get_action_dist_params(obs)
            dist = policy.actor.action_dist.proba_distribution(mean, log_std, **kwargs)
        if not isinstance(
            dist, DiagGaussianDistribution
        ):  # also rejects gSDE's StateDependentNoiseDistribution
            raise TypeError(
                f"unsupported SB3 action distribution {type(dist).__name__}: need a "
                "(squashed) diagonal Gaussian"
            )
        return dist

    def _noise(
        self,
        shape: tuple[int, ...],
        noise: torch.Tensor | None,
        generator: torch.Generator | None,
        device: torch.device,
    ) -> torch.Tensor:
        if noise is not None:
            if tuple(noise.shape) != shape:
                raise ValueError(f"`noise` must have shape {shape}, got {tuple(noise.shape)}")
            return noise.float()
        return torch.randn(
            shape, generator=generator, device=generator.device if generator is not None else device
        )


ALGORITHMS = ("SAC", "PPO", "A2C")


class _SpacesEnv:
    """The two spaces an SB3 algorithm needs to build its policy (never stepped)."""

    def __init__(self, observation_space: spaces.Box, action_space: spaces.Box) -> None:
        class _Env(gym.Env):
            def reset(self, *, seed=None, options=None):
                return observation_space.sample(), {}

            def step(self, action):  # pragma: no cover - never called
                raise RuntimeError("a spaces-only env is never stepped")

        self.env = _Env()
        self.env.observation_space, self.env.action_space = observation_space, action_space


def _box_json(box: spaces.Box) -> dict:
    return {"shape": list(box.shape), "low": box.low.ravel().tolist(), "high": box.high.ravel().tolist()}


def _box(d: dict) -> spaces.Box:
    shape = tuple(d["shape"])
    return spaces.Box(np.asarray(d["low"], np.float32).reshape(shape), np.asarray(d["high"], np.float32).reshape(shape),
                      dtype=np.float32)


def save_sb3_checkpoint(model: BaseAlgorithm, folder, *, env_id: str, extra: dict | None = None) -> None:
    """Saves ``model.policy``'s tensors as ``model.safetensors`` and how to rebuild it as ``config.json``.

    Never pickles: SB3's own ``model.save`` writes a zip of pickles, which this project does not ship.
    Only the policy is saved (no replay buffer, no optimiser state): enough to act, not to resume training.
    ``config.json`` records the weights' SHA-256 (``weights_sha256``), which loading verifies.
    """

    algo = type(model).__name__
    if algo not in ALGORITHMS:
        raise TypeError(f"`model` must be one of {ALGORITHMS}, got {algo}")
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.policy.state_dict().items()}
    save_file(state, str(out / "model.safetensors"))
    kwargs = {k: v for k, v in model.policy_kwargs.items() if k in ("net_arch", "log_std_init", "n_critics")}

    cfg = {"type": "sb3", "algorithm": algo, "env_id": env_id, "policy_kwargs": kwargs,
           "observation_space": _box_json(model.observation_space), "action_space": _box_json(model.action_space),
           **(extra or {}), "weights_sha256": weights_sha256(out)}  # checked by load_policy (policies.cards)
    (out / "config.json").write_text(json.dumps(cfg, indent=2) + "\n")


def load_sb3_checkpoint(folder) -> BaseAlgorithm:
    """Rebuilds the SB3 model saved by :func:`save_sb3_checkpoint` (policy weights only, on CPU).

    Raises:
        ValueError: the config names an unknown algorithm or the weights do not match it.
    """

    import stable_baselines3  # noqa: PLC0415  optional extra: sb3

    path = Path(folder)
    cfg = json.loads((path / "config.json").read_text())
    algo = cfg.get("algorithm")
    if cfg.get("type") != "sb3" or algo not in ALGORITHMS:
        raise ValueError(f"{path / 'config.json'}: `algorithm` must be one of {ALGORITHMS}, got {algo!r}")
    env = _SpacesEnv(_box(cfg["observation_space"]), _box(cfg["action_space"])).env
    extra = {"buffer_size": 1, "learning_starts": 0} if algo == "SAC" else {}
    model = getattr(stable_baselines3, algo)("MlpPolicy", env, policy_kwargs=cfg.get("policy_kwargs") or None,
                                             device="cpu", **extra)
    try:
        model.policy.load_state_dict(load_file(str(path / "model.safetensors")))
    except RuntimeError as e:
        raise ValueError(f"{path / 'model.safetensors'} does not match a {algo} policy with "
                         f"{cfg.get('policy_kwargs')}: {e}") from None
    model.policy.set_training_mode(False)
    return model


def load_sb3_policy(folder, *, chunk_size: int = 4, n_action_steps: int = 2, mode: Literal["hold", "iid"] = "hold"):
    """An :class:`SB3ChunkPolicy` around the checkpoint in ``folder`` (chunk settings from its config)."""

    cfg = json.loads((Path(folder) / "config.json").read_text())
    chunk = cfg.get("chunk", {})
    policy = SB3ChunkPolicy(load_sb3_checkpoint(folder), chunk_size=int(chunk.get("chunk_size", chunk_size)),
                            n_action_steps=int(chunk.get("n_action_steps", n_action_steps)),
                            mode=chunk.get("mode", mode), control_mode="default", env_id=cfg["env_id"],
                            gripper_index=None)
    policy.checkpoint_dir = str(folder)
    return policy
