"""Shared fixtures: a scripted loopback VLM server and a small synthetic verifier scene."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from eve_gym.testing import ScriptedVLMServer
from eve_gym.verifiers.base import VerifierInput

IMAGE_SIZE = 128
CHUNK, ACTION_DIM, NUM_CANDIDATES = 4, 4, 8
METRES_PER_UNIT = 0.02  # the fake controller: one unit of command moves the TCP 2 cm per step


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3, 4) OpenCV world->camera extrinsic of a camera at `eye` looking at `target`, world z up."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])
    return np.hstack([rot, (-rot @ eye)[:, None]])


def fake_primitive_mapper(
    disp: np.ndarray, gripper_cmd: float | None, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Spread `disp` evenly over `horizon` steps of the fake controller; gripper at the last dim."""
    traj = np.zeros((horizon, ACTION_DIM), np.float32)
    mask = np.zeros_like(traj, dtype=bool)
    traj[:, :3] = np.clip(disp / (horizon * METRES_PER_UNIT), -1, 1)
    mask[:, :3] = True
    if gripper_cmd is not None:
        traj[:, -1], mask[:, -1] = gripper_cmd, True
    return traj, mask


@pytest.fixture
def make_server() -> Iterator[Callable[..., ScriptedVLMServer]]:
    """Factory: `make_server(replies=..., **kw)` starts a server that is closed after the test."""
    servers: list[ScriptedVLMServer] = []

    def _make(*args: Any, **kwargs: Any) -> ScriptedVLMServer:
        server = ScriptedVLMServer(*args, **kwargs).start()
        servers.append(server)
        return server

    yield _make
    for server in servers:
        server.close()


@pytest.fixture
def make_input() -> Callable[..., VerifierInput]:
    """Factory for a `VerifierInput`: a camera 1 m in front of the robot, K=8 fanned-out candidates."""

    def _make(**overrides: Any) -> VerifierInput:
        rng = np.random.default_rng(0)
        image = np.full((IMAGE_SIZE, IMAGE_SIZE, 3), 90, np.uint8)
        image[IMAGE_SIZE // 2 :] = 60  # a darker "table" in the lower half
        tcp = np.array([0.0, 0.0, 0.2])
        angles = np.linspace(0, 2 * np.pi, NUM_CANDIDATES, endpoint=False)
        candidates = np.zeros((NUM_CANDIDATES, CHUNK, ACTION_DIM), np.float32)
        candidates[:, :, 1] = np.cos(angles)[:, None]
        candidates[:, :, 2] = np.sin(angles)[:, None]
        candidates[:, :, :3] += rng.normal(0, 0.05, (NUM_CANDIDATES, CHUNK, 3))
        candidates[:, :, 3] = 1.0
        steps = candidates[:, :, :3] * METRES_PER_UNIT * 2
        paths = np.concatenate([np.tile(tcp, (NUM_CANDIDATES, 1, 1)), tcp + np.cumsum(steps, axis=1)], axis=1)
        intrinsic = np.array([[120.0, 0, IMAGE_SIZE / 2], [0, 120.0, IMAGE_SIZE / 2], [0, 0, 1]])
        fields: dict[str, Any] = {
            "instruction": "pick up the red cube",
            "images": {"base_camera": image},
            "camera_params": {
                "base_camera": {
                    "intrinsic_cv": intrinsic,
                    "extrinsic_cv": look_at(np.array([1.0, 0, 0.5]), np.array([0.0, 0, 0.15])),
                }
            },
            "tcp_pose": np.r_[tcp, 1.0, 0, 0, 0],
            "control_mode": "pd_ee_delta_pos",
            "action_low": -np.ones(ACTION_DIM, np.float32),
            "action_high": np.ones(ACTION_DIM, np.float32),
            "candidates": candidates,
            "paths": paths.astype(np.float32),
            "gripper_index": -1,
            "goal_pos": np.array([0.0, 0.1, 0.1]),
            "primitive_mapper": fake_primitive_mapper,
            "meta": {"env_idx": 0, "episode_id": 3, "step": 16, "task": "PickCube-v1"},
        }
        fields.update(overrides)
        return VerifierInput(**fields)

    return _make


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Batched sampling with more torch threads than free cores is ~10x slower; keep every test at one."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
