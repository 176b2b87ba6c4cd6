"""Shared machinery of the project's generative chunk policies: observation transform,
normalisation, checkpoint I/O and the ChunkPolicy metadata."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from eve_gym.policies.base import GuidedSampleOutput, PolicyMetadata
from eve_gym.policies.configuration import PolicyConfig, load_config
from eve_gym.policies.normalize import MinMaxNormalizer
from eve_gym.policies.unet1d import ConditionalUnet1D

__all__ = ["GenerativeChunkPolicy", "CheckpointError", "Guidance", "SamplingOptions", "StochasticSteps",
           "parse_sampling"]

logger = logging.getLogger(__name__)


class CheckpointError(ValueError):
    """A checkpoint folder is missing files or does not match its config."""


@dataclass(frozen=True)
class Guidance:
    """What ``_integrate`` steers toward during a guided re-denoising (built by ``guided_sample``).

    Attributes:
        reference: (B, H, A) float, the reference z in the normalised action space.
        scale: the paper's beta_k / gamma (>= 0).
        steps: guide only the last n denoising steps (None = all).
        mask: (B, H, A) float 0/1 of the entries the reference defines, or None (all).
    """

    reference: torch.Tensor
    scale: float
    steps: int | None = None
    mask: torch.Tensor | None = None


@dataclass(frozen=True)
class StochasticSteps:
    """The stochastic part of a ``sample`` call, as ``_integrate`` reads it (built from :class:`SamplingOptions`).

    Attributes:
        mix: the share of re-drawn noise in each stochastic step (``SamplingOptions.mix``).
        steps: how many of the first integration steps are stochastic (``SamplingOptions.mix_steps``).
        rows: (N,) bool, the flattened candidates that explore (candidate 0 of each env stays nominal when
            ``keep_nominal``).
        generator: the child generator the extra noise comes from (:func:`child_generator`).
    """

    mix: float
    steps: int
    rows: torch.Tensor
    generator: torch.Generator | None


@dataclass(frozen=True)
class SamplingOptions:
    """Stochastic options of ``sample`` (the defaults are the shipped, deterministic sampler).

    Attributes:
        temperature: the initial noise of the exploring candidates is ``temperature * N(0, I)``
            (> 1 spreads the candidates; both families).
        mix: flow matching only: at each of the first ``mix_steps`` Euler steps the exploring
            candidates' noise estimate ``A_tau - tau v`` is re-drawn as ``sqrt(1 - mix^2) eps_hat +
            mix xi`` with fresh ``xi ~ N(0, I)`` before stepping to the next time (``mix = 0`` is
            exactly the Euler step; given the true clean action the step lands exactly on the
            interpolant at the next time, as DDIM with eta > 0 does). In [0, 1].
        mix_steps: how many of the first Euler steps are stochastic.
        keep_nominal: candidate 0 (the executed nominal chunk) keeps the shipped sampler bitwise,
            so a base arm is unchanged; only candidates 1..K-1 explore.
    """

    temperature: float = 1.0
    mix: float = 0.0
    mix_steps: int = 0
    keep_nominal: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.temperature) and self.temperature > 0):
            raise ValueError(f"`temperature` must be finite and > 0, got {self.temperature}")
        if not 0.0 <= self.mix <= 1.0:
            raise ValueError(f"`mix` must be in [0, 1], got {self.mix}")
        if self.mix_steps < 0 or self.mix_steps != int(self.mix_steps):
            raise ValueError(f"`mix_steps` must be an integer >= 0, got {self.mix_steps}")

    @property
    def is_default(self) -> bool:
        return self.temperature == 1.0 and (self.mix == 0.0 or self.mix_steps == 0)


def parse_sampling(specs) -> dict:
    """``("temperature=1.5", "mix=0.5")`` -> ``{"temperature": 1.5, "mix": 0.5}``, checked against
    :class:`SamplingOptions`; raises ValueError naming the bad item.

    Example:
        >>> parse_sampling(["temperature=1.5", "mix_steps=3"])
        {'temperature': 1.5, 'mix_steps': 3}
    """

    known = {f.name: f for f in dataclasses.fields(SamplingOptions)}
    out: dict = {}
    for spec in specs:
        key, sep, value = str(spec).partition("=")
        if not sep or key not in known:
            raise ValueError(f"expected KEY=VALUE with KEY in {sorted(known)}, got {spec!r}")
        try:
            if key == "keep_nominal":
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                out[key] = value.lower() in ("true", "1")
            elif key == "mix_steps":
                out[key] = _as_int(key, float(value))
            else:
                out[key] = float(value)
        except ValueError:
            raise ValueError(f"bad value for {key}: {value!r}") from None
    SamplingOptions(**out)  # range checks, one line naming the field
    return out


def child_generator(generator: torch.Generator | None) -> torch.Generator | None:
    """A generator seeded from ``generator``'s state, without drawing from it (None -> None).

    The stochastic sampling options draw their extra noise from it, so the parent's stream, and with
    it every later replan's initial noise, is the one the shipped sampler sees.
    """
    if generator is None:
        return None
    digest = hashlib.blake2b(generator.get_state().numpy().tobytes(), digest_size=8).digest()
    return torch.Generator(device=generator.device).manual_seed(int.from_bytes(digest, "little") >> 1)


POLICY_CLASSES: dict[str, type[GenerativeChunkPolicy]] = {}
"""``policy_type`` -> concrete policy class, filled as each modeling module is imported."""


class GenerativeChunkPolicy(nn.Module):
    """Base class: a UNet denoiser over normalised chunks, conditioned on O flat observations.

    Subclasses implement ``_integrate(cond, x, guidance, generator, stochastic=None)`` (the
    written-out denoising loop; ``guidance`` is a :class:`Guidance` or None; ``stochastic`` a
    :class:`StochasticSteps` or None) and ``compute_loss(obs, actions, generator)``. A subclass
    names the ``config.json`` ``policy_type`` it loads (``class DiffusionPolicy(GenerativeChunkPolicy,
    policy_type="diffusion")``); defining it registers it for :meth:`from_pretrained`.
    """

    policy_type: str = ""
    """The ``policy_type`` of ``config.json`` that this class loads ("" for the base class)."""

    def __init_subclass__(cls, policy_type: str | None = None, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if policy_type is not None:
            cls.policy_type = policy_type
            POLICY_CLASSES[policy_type] = cls

    def __init__(self, config: PolicyConfig, obs_normalizer: MinMaxNormalizer | None = None,
                 action_normalizer: MinMaxNormalizer | None = None) -> None:
        super().__init__()
        self.config = config
        d, a = config.obs_dim, config.action_dim
        self.obs_normalizer = obs_normalizer or MinMaxNormalizer(-torch.ones(d), torch.ones(d))
        self.action_normalizer = action_normalizer or MinMaxNormalizer(-torch.ones(a), torch.ones(a))
        self.register_buffer("obs_keep", torch.tensor(config.obs_keep or list(range(config.obs_dim_raw)),
                                                      dtype=torch.long))
        self.net = ConditionalUnet1D(a, d * config.n_obs_steps, down_dims=tuple(config.down_dims),
                                     step_embed_dim=config.step_embed_dim,
                                     kernel_size=config.kernel_size, n_groups=config.n_groups)
        self.metadata = PolicyMetadata(
            chunk_size=config.chunk_size, n_action_steps=config.n_action_steps,
            n_obs_steps=config.n_obs_steps, action_offset=config.action_offset, action_dim=a,
            obs_dim=d, control_mode=config.control_mode, env_id=config.env_id,
            action_low=tuple(config.action_low), action_high=tuple(config.action_high),
            gripper_index=config.gripper_index)
        self.sampling = SamplingOptions()

    def set_sampling(self, **options) -> SamplingOptions:
        """Sets the stochastic sampling options of ``sample`` (:class:`SamplingOptions` fields);
        unnamed fields keep their current value. Returns the options now in force.

        Example:
            >>> cfg = PolicyConfig(obs_dim_raw=5, action_dim=2, action_low=[-1, -1], action_high=[1, 1],
            ...                    down_dims=[8, 16])
            >>> GenerativeChunkPolicy(cfg).set_sampling(temperature=1.5).temperature
            1.5
        """

        known = {f.name for f in dataclasses.fields(SamplingOptions)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"unknown sampling options {unknown}; known: {sorted(known)}")
        if "mix_steps" in options:
            options["mix_steps"] = _as_int("mix_steps", options["mix_steps"])
        if "keep_nominal" in options:
            options["keep_nominal"] = bool(options["keep_nominal"])
        new = dataclasses.replace(self.sampling, **options)
        if new.mix > 0 and new.mix_steps > 0 and not self.supports_mix:
            raise ValueError(f"`mix` is a flow-matching option; {type(self).__name__} supports only "
                             f"`temperature`, got mix={new.mix}")
        self.sampling = new
        return self.sampling

    supports_mix: bool = False
    """Whether ``_integrate`` implements :attr:`SamplingOptions.mix`."""

    @property
    def noise_only(self) -> bool:
        """Whether ``sample`` / ``guided_sample`` draw nothing from ``generator`` when given ``noise``
        (a deterministic integrator and no stochastic sampling option), so one batched call with
        each row's noise drawn from its own generator serves B env rows."""
        mixing = self.sampling.mix > 0 and self.sampling.mix_steps > 0
        return not mixing and self._deterministic_integrator()

    def _deterministic_integrator(self) -> bool:
        return False

    # ------------------------------------------------------------------ conditioning
    def encode_obs(self, obs_history: torch.Tensor) -> torch.Tensor:
        """(B, O, D_raw) raw env observations -> (B, O * D) normalised condition."""
        if obs_history.ndim != 3 or obs_history.shape[1] != self.config.n_obs_steps:
            raise ValueError(f"`obs_history` must be (B, {self.config.n_obs_steps}, D), got "
                             f"{tuple(obs_history.shape)}")
        obs = obs_history.float()[..., self.obs_keep]
        return self.obs_normalizer.normalize(obs).flatten(1)

    def _noise(self, shape: tuple[int, ...], noise: torch.Tensor | None,
               generator: torch.Generator | None) -> torch.Tensor:
        dev = self.obs_keep.device
        if noise is not None:
            if tuple(noise.shape) != shape:
                raise ValueError(f"`noise` must have shape {shape}, got {tuple(noise.shape)}")
            return noise.float().to(dev)
        # drawn on the generator's device (the wrappers' generators are CPU ones), then moved: the same
        # numbers whatever device the network runs on
        on = generator.device if generator is not None else dev
        return torch.randn(shape, generator=generator, device=on).to(dev)

    # ------------------------------------------------------------------ ChunkPolicy
    @torch.no_grad()
    def sample(self, obs_history: torch.Tensor, num_samples: int = 1, *,
               generator: torch.Generator | None = None,
               noise: torch.Tensor | None = None) -> torch.Tensor:
        """K chunks per env from one batched call.

        Args:
            obs_history: (B, O, D_raw) float.
            num_samples: K.
            generator: seeds the initial noise (and DDPM's per-step noise).
            noise: (B, K, H, A) initial noise; overrides ``generator`` for the start (the
                ``temperature`` of :attr:`sampling` still scales it).

        Returns:
            (B, K, H, A) float32 chunks in env action units (not clipped).
        """
        b, k = obs_history.shape[0], num_samples
        h, a = self.config.chunk_size, self.config.action_dim
        caller, obs_history = obs_history.device, obs_history.to(self.obs_keep.device)  # --device: in, and back out
        x = self._noise((b, k, h, a), noise, generator)
        opts, explore = self.sampling, None
        if not opts.is_default:
            explore = torch.ones((b, k), dtype=torch.bool, device=x.device)
            if opts.keep_nominal:
                explore[:, 0] = False
            if opts.temperature != 1.0:
                x = torch.where(explore[..., None, None], x * opts.temperature, x)
            explore = explore.reshape(b * k)
        x = x.reshape(b * k, h, a)
        cond = self.encode_obs(obs_history).repeat_interleave(k, dim=0)
        if explore is not None and opts.mix > 0 and opts.mix_steps > 0:
            steps = StochasticSteps(opts.mix, opts.mix_steps, explore, child_generator(generator))
            x = self._integrate(cond, x, None, generator, stochastic=steps)
        else:
            x = self._integrate(cond, x, None, generator)
        return self.action_normalizer.unnormalize(x).reshape(b, k, h, a).to(caller)

    @torch.no_grad()
    def guided_sample(self, obs_history: torch.Tensor, reference: torch.Tensor, *,
                      guidance_scale: float, guidance_steps: int | None = None,
                      mask: torch.Tensor | None = None,
                      generator: torch.Generator | None = None,
                      noise: torch.Tensor | None = None) -> GuidedSampleOutput:
        """One chunk per env, re-denoised from fresh noise with guidance toward ``reference``.

        Args:
            obs_history: (B, O, D_raw).
            reference: (B, H, A) in env action units (the aggregated verifier trajectory z).
            guidance_scale: the paper's beta_k / gamma (0 reproduces ``sample`` bitwise).
            guidance_steps: guide only the last n denoising steps (None = all).
            mask: (B, H, A) bool, entries the reference defines (None = all).
            generator, noise: as in ``sample``; ``noise`` is (B, H, A).
        """
        b, h, a = obs_history.shape[0], self.config.chunk_size, self.config.action_dim
        if tuple(reference.shape) != (b, h, a):
            raise ValueError(f"`reference` must be ({b}, {h}, {a}), got {tuple(reference.shape)}")
        if guidance_scale < 0:
            raise ValueError(f"`guidance_scale` must be >= 0, got {guidance_scale}")
        caller, dev = obs_history.device, self.obs_keep.device
        obs_history, reference = obs_history.to(dev), reference.to(dev)
        mask = None if mask is None else mask.to(dev)
        x = self._noise((b, 1, h, a), None if noise is None else noise.reshape(b, 1, h, a), generator)
        x = x.reshape(b, h, a)
        z = self.action_normalizer.normalize(reference.float())
        m = None if mask is None else mask.to(x.dtype)
        guidance = Guidance(reference=z, scale=guidance_scale, steps=guidance_steps, mask=m)
        x = self._integrate(self.encode_obs(obs_history), x, guidance, generator)
        actions = self.action_normalizer.unnormalize(x)
        return GuidedSampleOutput(actions=actions.to(caller), max_abs=x.abs().amax(dim=(1, 2)).to(caller))

    def _integrate(self, cond, x, guidance, generator,
                   stochastic: StochasticSteps | None = None):  # pragma: no cover - abstract
        raise NotImplementedError

    def compute_loss(self, obs_history: torch.Tensor, actions: torch.Tensor,
                     generator: torch.Generator | None = None) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    # ------------------------------------------------------------------ I/O
    def save_pretrained(self, folder: str | Path) -> None:
        """Writes ``config.json`` and ``model.safetensors`` (never pickle)."""
        from safetensors.torch import save_file  # noqa: PLC0415  keeps safetensors off eve-eval --help (+1)

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.config.to_json(folder / "config.json")
        save_file({k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()},
                  str(folder / "model.safetensors"))

    @classmethod
    def from_pretrained(cls, folder: str | Path) -> GenerativeChunkPolicy:
        """Loads a checkpoint folder; raises :class:`CheckpointError` naming what is wrong."""
        from safetensors import SafetensorError  # noqa: PLC0415  keeps safetensors off eve-eval --help (+1)
        from safetensors.torch import load_file  # noqa: PLC0415  keeps safetensors off eve-eval --help (+1)

        folder = Path(folder)
        for name in ("config.json", "model.safetensors"):
            if not (folder / name).is_file():
                raise CheckpointError(f"checkpoint {folder} is missing {name}")
        try:
            config = load_config(folder / "config.json")
        except (ValueError, TypeError) as e:
            raise CheckpointError(str(e)) from None
        policy_cls = POLICY_CLASSES.get(config.policy_type)
        if policy_cls is None:
            raise CheckpointError(f"unknown policy_type {config.policy_type!r}; known: {sorted(POLICY_CLASSES)} "
                                  "(load with eve_gym.policies.factory.load_policy, which imports every policy class)")
        if cls is not GenerativeChunkPolicy and not issubclass(policy_cls, cls):
            raise CheckpointError(f"{folder} holds a {config.policy_type} policy, not {cls.__name__}")
        try:
            state = load_file(str(folder / "model.safetensors"))
        except (SafetensorError, OSError) as e:
            raise CheckpointError(f"{folder}/model.safetensors is unreadable: {e}") from None
        model = policy_cls(config)
        expected = model.state_dict()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        bad = [k for k in expected if k in state and tuple(state[k].shape) != tuple(expected[k].shape)]
        if missing or unexpected or bad:
            detail = "; ".join(s for s in [
                f"missing {missing[:5]}" if missing else "",
                f"unexpected {unexpected[:5]}" if unexpected else "",
                "shape mismatch " + ", ".join(f"{k}: file {tuple(state[k].shape)} vs config "
                                              f"{tuple(expected[k].shape)}" for k in bad[:5]) if bad else ""] if s)
            raise CheckpointError(f"{folder}/model.safetensors does not match config.json: {detail}")
        model.load_state_dict(state)
        model.eval()
        card = folder / "card.json"
        model.card = json.loads(card.read_text()) if card.is_file() else {}
        model.checkpoint_dir = str(folder)
        return model


def _as_int(name: str, value) -> int:
    if isinstance(value, bool) or float(value) != int(value):
        raise ValueError(f"`{name}` must be an integer, got {value!r}")
    return int(value)
