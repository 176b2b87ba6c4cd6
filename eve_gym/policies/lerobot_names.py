"""LeRobot's names for the wire's observation fields, and the batch a LeRobot policy reads from them.

LeRobot (``huggingface/lerobot``) names a policy's inputs ``observation.images.<camera>`` (float32 in
[0, 1], C x H x W after its preprocessing), ``observation.state`` (float32) and ``task`` (the
instruction, one string per sample). It cannot be installed next to eve_gym (it pins torch < 2.11), so a
LeRobot policy runs in its own venv behind a small server; this module is the mapping both sides use:

| EVE wire key (openpi's names) | LeRobot key | on the wire | in a LeRobot batch |
|---|---|---|---|
| ``observation/image`` | ``observation.images.<camera>`` | uint8 ([B,] [O,] H, W, 3) | float32 (.., 3, H, W) / 255 |
| ``observation/images/<camera>`` | ``observation.images.<camera>`` | uint8 | float32, as above |
| ``observation/state`` | ``observation.state`` | float32 ([B,] [O,] P) | float32, unchanged |
| ``prompt`` | ``task`` | str | list of B str |

A LeRobot server may also declare the LeRobot keys themselves in ``eve/inputs`` (the client resolves
``observation.images.<camera>`` to that env camera, :func:`eve_gym.policies.fields.camera_of`);
:func:`lerobot_inputs` writes such a declaration and :func:`to_lerobot` turns a request's validated
fields into the batch (torch tensors) that ``policy.select_action`` / ``predict_action_chunk`` read.
"""

from __future__ import annotations

import numpy as np
import torch

from eve_gym.policies import fields

__all__ = ["LEROBOT_NAMES", "lerobot_inputs", "lerobot_key", "to_lerobot"]

#: wire key -> LeRobot key (cameras: ``observation/images/<camera>`` -> ``observation.images.<camera>``).
LEROBOT_NAMES = {"observation/state": "observation.state", "prompt": "task"}


def lerobot_key(key: str, spec: fields.InputSpec | None = None, camera: str | None = None) -> str:
    """LeRobot's name of a wire key.

    Example:
        >>> lerobot_key("observation/image", camera="policy_camera"), lerobot_key("prompt")
        ('observation.images.policy_camera', 'task')
        >>> lerobot_key("observation/images/wrist"), lerobot_key("observation.state")
        ('observation.images.wrist', 'observation.state')
    """
    if key in LEROBOT_NAMES:
        return LEROBOT_NAMES[key]
    if key.startswith("observation.") or key == "task":
        return key  # already LeRobot's
    if key.startswith("observation/images/"):
        return "observation.images." + key.removeprefix("observation/images/")
    if (spec is not None and spec.type == fields.IMAGE) or key == "observation/image":
        cam = camera or (spec.camera if spec is not None else None)
        if cam is None:
            raise ValueError(f"{key!r}: name its camera to give it LeRobot's observation.images.<camera> name")
        return f"observation.images.{cam}"
    raise ValueError(f"{key!r} has no LeRobot name (known: {sorted(LEROBOT_NAMES)}, observation/images/<camera>)")


def lerobot_inputs(
    cameras: dict[str, tuple[int, int]], state_dim: int, *, frames: int | None = None, task: bool = True
) -> dict[str, fields.InputSpec]:
    """An ``eve/inputs`` declaration in LeRobot's names: one image per camera (H, W), the state, the task."""
    out = {
        f"observation.images.{cam}": fields.InputSpec(
            f"observation.images.{cam}", fields.IMAGE, (int(h), int(w), 3), frames, cam
        )
        for cam, (h, w) in cameras.items()
    }
    out["observation.state"] = fields.InputSpec("observation.state", fields.STATE, (int(state_dim),), frames)
    if task:
        out["task"] = fields.InputSpec("task", fields.PROMPT)
    return out


def to_lerobot(obs: dict, inputs: dict[str, fields.InputSpec]) -> dict:
    """Validated batched request fields (B, ...) -> a LeRobot batch under LeRobot's names.

    Images become float32 tensors in [0, 1] with channels first (``[O,] 3, H, W`` after B); the state a
    float32 tensor; the prompt ``task``, one string per env.
    """
    batch = next((int(v.shape[0]) for v in obs.values() if isinstance(v, np.ndarray)), 1)
    out: dict = {}
    for key, spec in inputs.items():
        name = lerobot_key(key, spec)
        x = obs[key]
        if spec.type == fields.IMAGE:
            out[name] = torch.from_numpy(np.array(x)).float().div_(255.0).movedim(-1, -3)
        elif spec.type == fields.STATE:
            out[name] = torch.from_numpy(np.array(x, dtype=np.float32))
        else:
            out[name] = [str(x)] * batch
    return out
