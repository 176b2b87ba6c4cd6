"""LeRobot's naming (observation.images.<camera>, observation.state, task) on the wire: a LeRobot-named
declaration is built from the env, refused where the env lacks a camera, and maps to LeRobot's batch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eve_gym.pixels import PixelLayout
from eve_gym.policies import fields
from eve_gym.policies.lerobot_names import lerobot_inputs, lerobot_key, to_lerobot

LAYOUT = PixelLayout(25, (64, 64, 3))
ENV = fields.EnvFields(LAYOUT.dim, LAYOUT, "put the red cube on the plate")


def hist(b: int = 2, o: int = 2) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.concatenate([rng.normal(size=(b, o, 25)), rng.integers(0, 256, (b, o, LAYOUT.image_dim))], -1).astype(
        np.float32
    )


def test_a_lerobot_named_declaration_is_built_from_the_env_and_read_as_lerobots_batch():
    declared = {k: v.to_dict() for k, v in lerobot_inputs({"policy_camera": (64, 64)}, 25, frames=2).items()}
    inputs = fields.parse_inputs(declared)  # as the client reads eve/inputs
    fields.check_inputs(inputs, ENV, 2)
    h = hist()
    req = fields.build_fields(inputs, h, ENV)
    assert set(req) == {"observation.images.policy_camera", "observation.state", "task"}
    assert fields.validate_fields(req, inputs, batched=True) == 2
    batch = to_lerobot(req, inputs)
    img = batch["observation.images.policy_camera"]
    assert img.shape == (2, 2, 3, 64, 64) and img.dtype == torch.float32 and 0 <= img.min() and img.max() <= 1
    want = torch.from_numpy(h[..., 25:].reshape(2, 2, 64, 64, 3)).permute(0, 1, 4, 2, 3) / 255
    torch.testing.assert_close(img, want, rtol=0, atol=1e-7)
    torch.testing.assert_close(batch["observation.state"], torch.from_numpy(h[..., :25]), rtol=0, atol=0)
    assert batch["task"] == ["put the red cube on the plate"] * 2


def test_openpi_names_map_to_lerobots_and_a_missing_camera_is_refused():
    inputs = fields.pixel_inputs(LAYOUT, 2)
    batch = to_lerobot(fields.build_fields(inputs, hist(b=1), ENV), inputs)
    assert set(batch) == {"observation.images.policy_camera", "observation.state", "task"}
    assert lerobot_key("observation/images/wrist") == "observation.images.wrist"
    with pytest.raises(ValueError, match="name its camera"):
        lerobot_key("observation/image")
    with pytest.raises(ValueError, match="no LeRobot name"):
        lerobot_key("eve/num_samples")
    wrist = fields.parse_inputs({k: v.to_dict() for k, v in lerobot_inputs({"wrist": (96, 96)}, 25).items()})
    with pytest.raises(ValueError, match=r"'observation.images.wrist': the env has no such camera"):
        fields.check_inputs(wrist, ENV, 2)
