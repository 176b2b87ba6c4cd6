"""An object with openpi's policy interface, ``infer(obs, *, noise=None)``, served to EVE with steering.

openpi serves pi0 / pi0.5 through ``openpi.policies.policy.Policy``: ``infer(obs, *, noise=None)`` takes
one observation (a map of named fields, e.g. ``observation/image`` uint8 H x W x 3,
``observation/state``, ``prompt``; the model's input transforms read them), an optional initial noise
of the action-chunk shape (H, A) or (1, H, A), and returns ``{"actions": (H, A), ...}`` in robot units
(its output transforms unnormalise). :class:`OpenPIAdapter` turns any such object into what
``eve-serve-policy`` serves (:class:`~eve_gym.policies.serve.PolicyServer`):

* **K candidates from K noises**: the noises are drawn from the caller's generator (the random state
  travels in the request as for every EVE policy); with ``batched=True`` (a model whose ``infer``
  takes a leading batch axis on every field and noise (N, H, A), as ``sample_actions`` does) all
  B x K candidates are one call, otherwise B x K calls of ``infer(obs, noise=(H, A))``.
* **guided sampling**, where the model exposes its flow velocity (pi0's denoising step, openpi's time
  convention: t = 1 is noise, t = 0 data, x <- x + dt v with dt = -1 / num_steps): the object has
  ``flow_velocity(obs, x_t, t) -> v`` on batched fields and (N, H, A) chunks in the model's action
  space, ``num_steps``, and ``to_model_actions`` / ``from_model_actions`` (env units to and from that
  space: openpi's action normalisation). The adapter runs the Euler loop in EVE's time (tau = 1 - t,
  velocity -v) with the paper's guidance (:func:`eve_gym.ops.guidance.guided_velocity`). Without
  these, only ``infer`` and ``sample`` are offered (the client uses select / override / average).

:class:`Pi0StandIn` is a stand-in for pi0 behind exactly that interface: the shipped pixel flow policy
(``PutCubeOnPlate-v1-pixel-flow``: camera image + proprioception, flow matching) with openpi's
``infer`` contract and a ``flow_velocity``. It is not pi0 (no language model, no PaliGemma; the prompt
is accepted and unused: the policy is single-task), so that the whole path, openpi-style object ->
adapter -> ``eve-serve-policy`` -> ``RemoteChunkPolicy`` -> the steered stack, runs and is tested here
(``eve-serve-policy --policy PutCubeOnPlate-v1-pixel-flow --openpi-stand-in``).
"""

from __future__ import annotations

import numpy as np
import torch

from eve_gym.ops.guidance import guided_step_mask, guided_velocity
from eve_gym.policies import fields
from eve_gym.policies.base import GuidedSampleOutput, PolicyMetadata
from eve_gym.policies.factory import load_policy
from eve_gym.policies.flow_matching.modeling_flow_matching import TIME_SCALE

__all__ = ["OpenPIAdapter", "Pi0StandIn", "openpi_stand_in"]


def _one(obs: dict, i: int) -> dict:
    """Env ``i`` of batched fields, unbatched (openpi's ``infer`` takes one observation)."""
    return {k: (v[i] if isinstance(v, np.ndarray) else v) for k, v in obs.items()}


def _repeat(obs: dict, k: int) -> dict:
    """Batched fields (B, ...) -> (B * K, ...), each env repeated K times (prompts kept)."""
    return {key: (np.repeat(v, k, axis=0) if isinstance(v, np.ndarray) else v) for key, v in obs.items()}


class OpenPIAdapter:
    """A ChunkPolicy over named fields backed by an object with openpi's ``infer(obs, *, noise=None)``.

    Served by ``PolicyServer`` (which hands it the request's validated fields, batched); see the
    module docstring for what each serving mode needs and costs.

    Args:
        model: ``infer(obs, *, noise=None) -> {"actions": (H, A)}`` (``(N, H, A)`` with ``batched``);
            optionally ``flow_velocity``, ``num_steps``, ``to_model_actions``, ``from_model_actions``.
        metadata: the :class:`PolicyMetadata` EVE needs (chunk size, executed steps, bounds...).
        inputs: the fields ``model`` reads (:class:`~eve_gym.policies.fields.InputSpec` by key), declared
            to clients in ``eve/inputs``.
        batched: ``model.infer`` takes a leading batch axis (one call for B x K candidates).
        noise_shape: (H, A_model) of the model's noise when it differs from the chunk's (H, A): pi0 pads
            actions to 32 dims and its output transforms cut them to the robot's (e.g. (50, 32) for a
            7-dim arm). ``to_model_actions`` then pads a reference to A_model; the guidance mask gives
            the padded dims no weight.

    Example:
        >>> from eve_gym.policies.fields import InputSpec
        >>> class Echo:  # an openpi-style policy: the chunk is the noise plus the state's mean
        ...     def infer(self, obs, *, noise=None):
        ...         return {"actions": noise + obs["observation/state"].mean()}
        >>> meta = PolicyMetadata(4, 2, 1, 0, 2, 3, "pd_ee_delta_pos", "X-v1", (-1.0, -1.0), (1.0, 1.0))
        >>> pol = OpenPIAdapter(Echo(), metadata=meta,
        ...                     inputs={"observation/state": InputSpec("observation/state", "state", (3,))})
        >>> pol.sample({"observation/state": np.ones((2, 3), np.float32)}, 5).shape
        torch.Size([2, 5, 4, 2])

    Change logs:
        v0.1.0: added.
    """

    checkpoint_dir = None

    def __init__(
        self,
        model,
        *,
        metadata: PolicyMetadata,
        inputs: dict[str, fields.InputSpec],
        batched: bool = False,
        card: dict | None = None,
        noise_shape: tuple[int, int] | None = None,
    ) -> None:
        if not callable(getattr(model, "infer", None)):
            raise TypeError(f"`model` must have openpi's infer(obs, *, noise=None), got {type(model).__name__}")
        if not isinstance(metadata, PolicyMetadata):
            raise TypeError(f"`metadata` must be a PolicyMetadata, got {type(metadata).__name__}")
        if not inputs or not all(isinstance(v, fields.InputSpec) for v in inputs.values()):
            raise TypeError("`inputs` must map keys to eve_gym.policies.fields.InputSpec")
        self.model, self.metadata, self.inputs, self.batched = model, metadata, dict(inputs), bool(batched)
        self.card = dict(card or {})
        self.noise_shape = tuple(int(n) for n in noise_shape) if noise_shape else self._shape()
        if len(self.noise_shape) != 2 or self.noise_shape[1] < metadata.action_dim:
            raise ValueError(
                f"`noise_shape` must be (H, A_model) with A_model >= {metadata.action_dim}, got {noise_shape}"
            )
        self.guidable = all(
            callable(getattr(model, n, None)) for n in ("flow_velocity", "to_model_actions", "from_model_actions")
        ) and isinstance(getattr(model, "num_steps", None), int)

    def _shape(self) -> tuple[int, int]:
        return self.metadata.chunk_size, self.metadata.action_dim

    def _infer(self, obs: dict, noise: np.ndarray, batched: bool) -> np.ndarray:
        out = self.model.infer(obs, noise=noise)
        actions = np.asarray(out["actions"] if isinstance(out, dict) else out, dtype=np.float32)
        want = ((noise.shape[0],) if batched else ()) + self._shape()
        if actions.shape != want:
            raise ValueError(f"the model's infer returned actions {actions.shape}, expected {want}")
        return actions

    def sample(
        self,
        obs: dict,
        num_samples: int,
        *,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, K, H, A) chunks: K noises per env (drawn from ``generator`` as the in-process policies do)."""
        b, k, (h, a) = self._batch(obs), int(num_samples), self._shape()
        shape = (b, k, *self.noise_shape)
        if noise is None:
            noise = torch.randn(shape, generator=generator)
        if tuple(noise.shape) != shape:
            raise ValueError(f"`noise` must have shape {shape}, got {tuple(noise.shape)}")
        z = noise.float().numpy()
        if self.batched:
            out = self._infer(_repeat(obs, k), z.reshape(b * k, *self.noise_shape), True).reshape(b, k, h, a)
        else:
            out = np.stack([np.stack([self._infer(_one(obs, i), z[i, j], False) for j in range(k)]) for i in range(b)])
        return torch.from_numpy(out)

    @property
    def guided_sample(self):
        """Guided sampling; absent (AttributeError) when the model exposes no flow velocity."""
        if not self.guidable:
            raise AttributeError(
                "the model exposes no flow_velocity / num_steps / to_model_actions / "
                "from_model_actions: serve infer and sample only"
            )
        return self._guided_sample

    @torch.no_grad()
    def _guided_sample(
        self,
        obs: dict,
        reference: torch.Tensor,
        *,
        guidance_scale: float,
        guidance_steps: int | None = None,
        mask: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
    ) -> GuidedSampleOutput:
        b, (h, a) = self._batch(obs), self._shape()
        if tuple(reference.shape) != (b, h, a):
            raise ValueError(f"`reference` must be ({b}, {h}, {a}), got {tuple(reference.shape)}")
        shape = (b, *self.noise_shape)
        x = (torch.randn(shape, generator=generator) if noise is None else noise.reshape(shape)).float()
        z = torch.as_tensor(self.model.to_model_actions(reference.float()), dtype=torch.float32)
        if tuple(z.shape) != shape:
            raise ValueError(f"the model's to_model_actions gave {tuple(z.shape)}, expected {shape}")
        m = None if mask is None else mask.float()
        if self.noise_shape[1] != a:  # padded model dims: no guidance there
            m = torch.ones(b, h, a) if m is None else m
            m = torch.nn.functional.pad(m, (0, self.noise_shape[1] - a))
        n = self.model.num_steps
        guided, dt = guided_step_mask(n, guidance_steps), 1.0 / n
        for i in range(n):
            tau = i * dt  # EVE's time: 0 noise -> 1 data; openpi's t = 1 - tau, its velocity the negative
            v = -torch.as_tensor(self.model.flow_velocity(obs, x, 1.0 - tau), dtype=torch.float32)
            if guided[i]:
                v = guided_velocity(v, x, tau, z, guidance_scale, m)
            x = x + dt * v
        actions = torch.as_tensor(self.model.from_model_actions(x), dtype=torch.float32)
        return GuidedSampleOutput(actions=actions, max_abs=x.abs().amax(dim=(1, 2)))

    def _batch(self, obs: dict) -> int:
        arr = next((v for v in obs.values() if isinstance(v, np.ndarray)), None)
        if arr is None:
            raise ValueError("the observation has no array field")
        return int(arr.shape[0])


class Pi0StandIn:
    """A stand-in for pi0 behind openpi's interface: a shipped pixel flow policy with ``infer(obs, noise=)``.

    ``obs`` holds ``observation/image`` (O, H, W, 3) uint8 and ``observation/state`` (O, P) float32 (the
    policy camera and proprioception of the O frames; a leading batch axis is allowed), and ``prompt``
    (accepted, unused: the policy is single-task). ``noise``: the initial noise (H, A) or (N, H, A), in
    the model's normalised action space, as openpi's. ``flow_velocity`` is the network's velocity in
    openpi's time convention, so :class:`OpenPIAdapter` can guide it.
    """

    def __init__(self, policy) -> None:
        if getattr(policy.config, "policy_type", None) != "flow_matching" or getattr(policy, "layout", None) is None:
            raise TypeError("the pi0 stand-in needs a pixel flow-matching policy (e.g. PutCubeOnPlate-v1-pixel-flow)")
        self.policy, self.layout = policy, policy.layout
        self.num_steps = int(policy.config.num_inference_steps)
        self.metadata = {"stand_in_for": "pi0", "policy": str(getattr(policy, "checkpoint_dir", "") or "")}

    def _flat(self, obs: dict) -> tuple[torch.Tensor, bool]:
        img, state = np.asarray(obs["observation/image"]), np.asarray(obs["observation/state"], np.float32)
        single = img.ndim == 4
        if single:
            img, state = img[None], state[None]
        b, o = img.shape[:2]
        flat = np.concatenate([state, img.reshape(b, o, -1).astype(np.float32)], axis=-1)
        return torch.from_numpy(flat), single

    @torch.no_grad()
    def infer(self, obs: dict, *, noise: np.ndarray | None = None) -> dict:
        hist, single = self._flat(obs)
        b, (h, a) = hist.shape[0], (self.policy.config.chunk_size, self.policy.config.action_dim)
        x = None if noise is None else torch.as_tensor(np.asarray(noise, np.float32)).reshape(b, 1, h, a)
        actions = self.policy.sample(hist, 1, noise=x)[:, 0]
        return {"actions": (actions[0] if single else actions).numpy()}

    @torch.no_grad()
    def flow_velocity(self, obs: dict, x_t: torch.Tensor, t: float) -> torch.Tensor:
        hist, _ = self._flat(obs)
        tau = 1.0 - t
        t_in = torch.full((x_t.shape[0],), tau * TIME_SCALE)
        return -self.policy.net(x_t, t_in, self.policy.encode_obs(hist))

    def to_model_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return self.policy.action_normalizer.normalize(actions)

    def from_model_actions(self, x: torch.Tensor) -> torch.Tensor:
        return self.policy.action_normalizer.unnormalize(x)


def openpi_stand_in(
    name: str = "PutCubeOnPlate-v1-pixel-flow", *, batched: bool = True, guided: bool = True
) -> OpenPIAdapter:
    """The shipped pixel flow policy as a pi0 stand-in (:class:`Pi0StandIn`) behind :class:`OpenPIAdapter`.

    ``batched=False`` serves K candidates by K ``infer`` calls; ``guided=False`` hides the velocity (no
    guided sampling), as for an openpi policy whose sampling loop is not opened up.
    """

    policy = load_policy(name)
    model = Pi0StandIn(policy)
    if not guided:
        model = _InferOnly(model)
    inputs = fields.pixel_inputs(policy.layout, policy.metadata.n_obs_steps)
    return OpenPIAdapter(
        model,
        metadata=policy.metadata,
        inputs=inputs,
        batched=batched,
        card={"stand_in_for": "pi0", **(policy.card or {})},
    )


class _InferOnly:
    """Only the ``infer`` of an openpi-style object (its velocity hidden)."""

    def __init__(self, model) -> None:
        self._model = model

    def infer(self, obs: dict, *, noise: np.ndarray | None = None) -> dict:
        return self._model.infer(obs, noise=noise)
