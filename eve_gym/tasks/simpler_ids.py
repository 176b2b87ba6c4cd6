"""The SimplerEnv-style tasks' names, cameras and per-task constants, without the scene (no simulator).

:mod:`eve_gym.tasks.simpler_scene` builds the scenes from these; the task registry
(:mod:`eve_gym.tasks.registry`), preflight and training read them without importing ManiSkill.

Example:
    >>> pixel_id("PutCubeOnPlate-v1"), PIXEL_IDS[0] == pixel_id(SIMPLER_IDS[0])
    ('PutCubeOnPlatePixels-v1', True)
"""

from __future__ import annotations

__all__ = [
    "CLEARANCE",
    "INSTRUCTIONS",
    "PIXEL_IDS",
    "POLICY_CAMERA",
    "POLICY_IMAGE_SIZE",
    "SIMPLER_IDS",
    "VERIFIER_CAMERA",
    "pixel_id",
]

POLICY_CAMERA = "policy_camera"
"""The camera a pixel-conditioned policy observes."""
VERIFIER_CAMERA = "base_camera"
POLICY_IMAGE_SIZE = 64

SIMPLER_IDS = ("PutCubeOnPlate-v1", "PutSphereInBasket-v1", "StackGreenOnYellow-v1")
INSTRUCTIONS = {
    "PutCubeOnPlate-v1": "put the red cube on the plate",
    "PutSphereInBasket-v1": "put the blue ball into the yellow basket",
    "StackGreenOnYellow-v1": "stack the green block on the yellow block",
}
"""Each task's language instruction (the scene's ``instruction``, SimplerEnv's ``get_language_instruction``)."""
CLEARANCE = {"PutCubeOnPlate-v1": 0.05, "PutSphereInBasket-v1": 0.08, "StackGreenOnYellow-v1": 0.04}
"""How far (m) above the place point the expert and the oracle carry the source before lowering it."""


def pixel_id(env_id: str) -> str:
    """``"PutCubeOnPlate-v1"`` -> ``"PutCubeOnPlatePixels-v1"``, the same task observed as flat pixels."""
    name, _, version = env_id.rpartition("-v")
    return f"{name}Pixels-v{version}"


PIXEL_IDS = tuple(pixel_id(i) for i in SIMPLER_IDS)
