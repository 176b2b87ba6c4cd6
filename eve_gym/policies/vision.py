"""Pixel-conditioned chunk policies: a small CNN image encoder plus proprioception, same ChunkPolicy contract.

The steering stack keeps observations as one flat (B, O, D) history (``ChunkExecution``), so an image
observation travels flattened: :class:`FlatPixelObs` turns a ManiSkill ``obs_mode="rgb"`` dict into
``[proprioception (P) | image (H * W * 3, uint8 values as float)]`` with the layout in a
:class:`~eve_gym.pixels.PixelLayout`. A pixel policy (:class:`PixelDiffusionPolicy`,
:class:`PixelFlowMatchingPolicy`)
splits that vector again in ``encode_obs``: the proprioception is min-max normalised as in the state
policies (``config.obs_keep`` are its indices), the image goes through :class:`SpatialSoftmaxEncoder`
(Diffusion Policy's ResNet-lite idea, kept to a few conv layers for the CPU), and the condition is
the concatenation over the O steps. ``sample`` encodes each env's images once and repeats the
condition over the K candidates, so K costs no extra image encoding.

Checkpoints: ``config.json`` + ``model.safetensors`` as for every policy, plus ``vision.json`` (the
layout and the encoder size); :func:`load_pixel_policy` reads them, and
:func:`eve_gym.policies.factory.load_policy` does when ``vision.json`` is present.
"""
from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from safetensors.torch import load_file
from torch import nn

from eve_gym.pixels import PixelLayout
from eve_gym.policies.configuration import PolicyConfig, load_config
from eve_gym.policies.diffusion.modeling_diffusion import DiffusionPolicy
from eve_gym.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy
from eve_gym.policies.modeling import CheckpointError
from eve_gym.policies.normalize import MinMaxNormalizer
from eve_gym.policies.unet1d import ConditionalUnet1D

__all__ = ["FlatPixelObs", "PixelDiffusionPolicy", "PixelFlowMatchingPolicy",
           "SpatialSoftmaxEncoder", "fit_normalizers", "load_pixel_policy", "make_pixel_policy",
           "random_shift"]

def random_shift(obs: torch.Tensor, layout: PixelLayout, pad: int,
                 generator: torch.Generator | None = None) -> torch.Tensor:
    """Random-shift augmentation of flat pixel observation windows (DrQ's; Diffusion Policy's random crop).

    Each window's images are padded by ``pad`` pixels (edge replication) and cropped back to their size at
    one random offset in [0, 2 * pad] per axis, the same offset for all O frames of the window (so the
    motion between frames is kept). The proprioception is unchanged. ``pad = 0`` returns ``obs`` itself.

    Args:
        obs: (B, O, D) flat pixel observations (``layout``), image values 0..255.
        layout: where the image sits in D.
        pad: the largest shift, in pixels.
        generator: the offsets' random source (training's own generator keeps a run seeded).

    Example:
        >>> lay = PixelLayout(1, (4, 4, 1))
        >>> obs = torch.cat([torch.zeros(1, 1, 1), torch.arange(16.).reshape(1, 1, 16)], -1)
        >>> random_shift(obs, lay, 1, torch.Generator().manual_seed(0)).shape
        torch.Size([1, 1, 17])
    """
    if pad <= 0:
        return obs
    if obs.ndim != 3:
        raise ValueError(f"`obs` must be (B, O, D) windows, got {tuple(obs.shape)}")
    b, o, _ = obs.shape
    h, w, c = layout.image_shape
    p = layout.proprio_dim
    img = obs[..., p:].reshape(b, o, h, w, c).permute(0, 1, 4, 2, 3).reshape(b, o * c, h, w)
    padded = torch.nn.functional.pad(img, (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator).tolist()
    crops = torch.stack([padded[i, :, dy:dy + h, dx:dx + w] for i, (dy, dx) in enumerate(offsets)])
    crops = crops.reshape(b, o, c, h, w).permute(0, 1, 3, 4, 2).reshape(b, o, h * w * c)
    return torch.cat([obs[..., :p], crops], dim=-1)


class FlatPixelObs(gym.ObservationWrapper):
    """A ManiSkill env in ``obs_mode="rgb"`` (dict observations) as flat pixel observations (B, D).

    Example (needs a SimplerEnv-style task, :mod:`eve_gym.tasks.simpler_scene`)::

        env = FlatPixelObs(make_env("PutCubeOnPlate-v1", obs_mode="rgb", control_mode="pd_ee_delta_pos"))
        obs, info = env.reset(seed=0)   # (1, 25 + 64 * 64 * 3)
    """

    def __init__(self, env: gym.Env, camera: str = "policy_camera") -> None:
        super().__init__(env)
        sensor = env.unwrapped._sensors[camera]
        h, w = int(sensor.camera.get_height()), int(sensor.camera.get_width())
        agent = env.unwrapped.agent.robot
        p = 2 * len(agent.get_qpos()[0]) + 7
        self.layout = PixelLayout(p, (h, w, 3), camera)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.layout.dim,), np.float32)

    def observation(self, observation):
        return self.layout.flatten(observation)


class SpatialSoftmaxEncoder(nn.Module):
    """(N, C, H, W) images in [0, 1] -> (N, F) features: a small conv stack, then spatial soft-argmax.

    Four 3x3 convolutions (GroupNorm, ReLU; the 2nd and 3rd with stride 2), a 1x1 convolution to
    ``num_keypoints`` maps, a spatial softmax giving each map's expected (x, y) (Levine et al. 2016;
    Diffusion Policy's image encoder), and a linear layer to ``feature_dim``.

    Example:
        >>> enc = SpatialSoftmaxEncoder(feature_dim=16, channels=8, num_keypoints=4)
        >>> enc(torch.rand(2, 3, 32, 32)).shape
        torch.Size([2, 16])
    """

    def __init__(self, in_channels: int = 3, feature_dim: int = 64, channels: int = 32, num_keypoints: int = 16):
        super().__init__()

        def block(c_in: int, c_out: int, stride: int) -> list[nn.Module]:
            return [nn.Conv2d(c_in, c_out, 3, stride, 1), nn.GroupNorm(min(8, c_out), c_out), nn.ReLU()]

        c = channels
        self.conv = nn.Sequential(*block(in_channels, c, 1), *block(c, c, 2), *block(c, 2 * c, 2),
                                  *block(2 * c, 2 * c, 1), nn.Conv2d(2 * c, num_keypoints, 1))
        self.out = nn.Linear(2 * num_keypoints, feature_dim)
        self.feature_dim = feature_dim

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        maps = self.conv(img * 2.0 - 1.0)
        n, k, h, w = maps.shape
        attn = torch.softmax(maps.reshape(n, k, h * w), dim=-1).reshape(n, k, h, w)
        ys = torch.linspace(-1, 1, h, device=img.device)
        xs = torch.linspace(-1, 1, w, device=img.device)
        kx = (attn.sum(dim=2) * xs).sum(-1)
        ky = (attn.sum(dim=3) * ys).sum(-1)
        return self.out(torch.cat([kx, ky], dim=-1))


class _PixelConditioning:
    """Mixin placed before a concrete :class:`~eve_gym.policies.modeling.GenerativeChunkPolicy`."""

    def _init_pixel(self, layout: PixelLayout, encoder: dict) -> None:
        cfg = self.config
        if list(cfg.obs_keep) != list(range(layout.proprio_dim)) or cfg.obs_dim_raw != layout.dim:
            raise ValueError(f"a pixel policy's config needs obs_keep = range({layout.proprio_dim}) (the "
                             f"proprioception) and obs_dim_raw = {layout.dim}, got {len(cfg.obs_keep)} kept of "
                             f"{cfg.obs_dim_raw}")
        self.layout, self.encoder_config = layout, dict(encoder)
        self.image_encoder = SpatialSoftmaxEncoder(layout.image_shape[2], **self.encoder_config)
        cond = (layout.proprio_dim + self.image_encoder.feature_dim) * cfg.n_obs_steps
        self.net = ConditionalUnet1D(cfg.action_dim, cond, down_dims=tuple(cfg.down_dims),
                                     step_embed_dim=cfg.step_embed_dim, kernel_size=cfg.kernel_size,
                                     n_groups=cfg.n_groups)

    def encode_obs(self, obs_history: torch.Tensor) -> torch.Tensor:
        """(B, O, D_raw) flat pixel observations -> (B, O * (P + F)) condition."""
        if obs_history.ndim != 3 or obs_history.shape[1] != self.config.n_obs_steps:
            raise ValueError(f"`obs_history` must be (B, {self.config.n_obs_steps}, D), got "
                             f"{tuple(obs_history.shape)}")
        proprio, img = self.layout.split(obs_history.float())
        b, o = proprio.shape[:2]
        feat = self.image_encoder(img.reshape(b * o, *img.shape[2:])).reshape(b, o, -1)
        return torch.cat([self.obs_normalizer.normalize(proprio), feat], dim=-1).flatten(1)

    def save_pretrained(self, folder) -> None:
        super().save_pretrained(folder)
        Path(folder, "vision.json").write_text(json.dumps(
            {"layout": self.layout.to_dict(), "encoder": self.encoder_config, "policy_type": self.config.policy_type},
            indent=2))


class PixelDiffusionPolicy(_PixelConditioning, DiffusionPolicy):
    """Diffusion Policy over chunks, conditioned on images and proprioception (see the module docs)."""

    def __init__(self, config: PolicyConfig, layout: PixelLayout, encoder: dict | None = None, *args, **kwargs):
        DiffusionPolicy.__init__(self, config, *args, **kwargs)
        self._init_pixel(layout, encoder or {})


class PixelFlowMatchingPolicy(_PixelConditioning, FlowMatchingPolicy):
    """Flow matching over chunks, conditioned on images and proprioception (see the module docs)."""

    def __init__(self, config: PolicyConfig, layout: PixelLayout, encoder: dict | None = None, *args, **kwargs):
        FlowMatchingPolicy.__init__(self, config, *args, **kwargs)
        self._init_pixel(layout, encoder or {})


def make_pixel_policy(layout: PixelLayout, *, policy_type: str = "diffusion", encoder: dict | None = None,
                      obs_normalizer: MinMaxNormalizer | None = None,
                      action_normalizer: MinMaxNormalizer | None = None, **config) -> _PixelConditioning:
    """A pixel policy for ``layout``; ``config`` are :class:`PolicyConfig` fields (sizes, schedule...).

    Example:
        >>> lay = PixelLayout(5, (16, 16, 3))
        >>> enc = {"feature_dim": 8, "channels": 4, "num_keypoints": 2}
        >>> pol = make_pixel_policy(lay, action_dim=2, action_low=[-1, -1], action_high=[1, 1], down_dims=[8, 16],
        ...                         num_inference_steps=2, encoder=enc)
        >>> pol.sample(torch.rand(3, 2, lay.dim) * 255, 4).shape
        torch.Size([3, 4, 16, 2])
    """
    cfg = PolicyConfig(policy_type=policy_type, obs_dim_raw=layout.dim, obs_keep=list(range(layout.proprio_dim)),
                       **config)
    cls = {"diffusion": PixelDiffusionPolicy, "flow_matching": PixelFlowMatchingPolicy}[cfg.policy_type]
    return cls(cfg, layout, encoder, obs_normalizer, action_normalizer)


def load_pixel_policy(folder) -> _PixelConditioning:
    """Loads a pixel policy checkpoint folder (``config.json``, ``model.safetensors``, ``vision.json``)."""

    folder = Path(folder)
    for name in ("config.json", "model.safetensors", "vision.json"):
        if not (folder / name).is_file():
            raise CheckpointError(f"pixel checkpoint {folder} is missing {name}")
    cfg = load_config(folder / "config.json")
    vis = json.loads((folder / "vision.json").read_text())
    layout = PixelLayout.from_dict(vis["layout"])
    cls = {"diffusion": PixelDiffusionPolicy, "flow_matching": PixelFlowMatchingPolicy}[cfg.policy_type]
    model = cls(cfg, layout, vis.get("encoder", {}))
    state = load_file(str(folder / "model.safetensors"))
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(f"{folder}/model.safetensors does not match config.json + vision.json: "
                              f"{str(e).splitlines()[0]}") from None
    model.eval()
    card = folder / "card.json"
    model.card = json.loads(card.read_text()) if card.is_file() else {}
    model.checkpoint_dir = str(folder)
    return model


def fit_normalizers(data, layout: PixelLayout, *, obs_min_range: float = 0.05, action_min_range: float = 0.05):
    """Min-max normalisers of the proprioception and the actions of a pixel dataset (as eve-train does)."""
    obs_n = MinMaxNormalizer.fit(data.obs[:, -1, :layout.proprio_dim], min_range=obs_min_range)
    act_n = MinMaxNormalizer.fit(data.actions.reshape(-1, data.actions.shape[-1]), min_range=action_min_range)
    return obs_n, act_n

