"""Where the proprioception and the image sit in a flat pixel observation (the ``...Pixels-v1`` tasks).

A base module (torch only): the tasks that produce the layout and the policies that read it both import it.

The env produces it (:class:`eve_gym.tasks.simpler_scene.SimplerTabletopEnv` with ``flat_pixels``); the pixel
policies (:mod:`eve_gym.policies.vision`) and training's rgb demos (:mod:`eve_gym.training.dataset`) read it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["PROPRIO_KEYS", "PixelLayout"]

PROPRIO_KEYS = ("agent/qpos", "agent/qvel", "extra/tcp_pose")


@dataclass(frozen=True)
class PixelLayout:
    """Where the proprioception and the image sit in a flat pixel observation.

    Attributes:
        proprio_dim: P, the leading entries (qpos, qvel, tcp_pose: 25 on the Panda).
        image_shape: (H, W, C) of the image that follows, row-major, values 0..255.
        camera: the sensor the image comes from.
    """

    proprio_dim: int
    image_shape: tuple[int, int, int]
    camera: str = "policy_camera"

    @property
    def image_dim(self) -> int:
        h, w, c = self.image_shape
        return h * w * c

    @property
    def dim(self) -> int:
        return self.proprio_dim + self.image_dim

    def split(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., D) -> proprio (..., P) and images (..., C, H, W) in [0, 1]."""
        if obs.shape[-1] != self.dim:
            raise ValueError(
                f"pixel observation must have {self.dim} entries (P {self.proprio_dim} + "
                f"image {self.image_shape}), got {obs.shape[-1]}"
            )
        h, w, c = self.image_shape
        img = obs[..., self.proprio_dim :].reshape(*obs.shape[:-1], h, w, c)
        return obs[..., : self.proprio_dim], img.movedim(-1, -3) / 255.0

    def flatten(self, obs: dict) -> torch.Tensor:
        """A ManiSkill rgb-mode obs dict (batched) -> (B, D) float32."""
        rgb = torch.as_tensor(obs["sensor_data"][self.camera]["rgb"])
        n = rgb.shape[0]
        parts = [torch.as_tensor(obs[k.split("/")[0]][k.split("/")[1]]).float().reshape(n, -1) for k in PROPRIO_KEYS]
        if tuple(rgb.shape[1:]) != tuple(self.image_shape):
            raise ValueError(f"camera {self.camera!r} gives {tuple(rgb.shape[1:])}, the layout says {self.image_shape}")
        flat = torch.cat(parts + [rgb.reshape(rgb.shape[0], -1).float()], dim=1)
        if flat.shape[1] != self.dim:
            raise ValueError(
                f"proprioception has {flat.shape[1] - self.image_dim} entries, the layout says {self.proprio_dim}"
            )
        return flat

    def to_dict(self) -> dict:
        return {"proprio_dim": self.proprio_dim, "image_shape": list(self.image_shape), "camera": self.camera}

    @classmethod
    def from_dict(cls, d: dict) -> PixelLayout:
        shape = tuple(int(x) for x in d["image_shape"])
        return cls(int(d["proprio_dim"]), shape, str(d.get("camera", "policy_camera")))
