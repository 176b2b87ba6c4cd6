"""Loading policies: shipped checkpoints by name, checkpoint folders by path (lazy imports)."""
from __future__ import annotations

from pathlib import Path

from eve_gym.policies.cards import CHECKPOINT_DIR, available_checkpoints, verify_weights

__all__ = ["CHECKPOINT_DIR", "available_checkpoints", "default_checkpoint", "get_policy_class", "load_policy"]

#: task -> shipped checkpoint used when none is named.
DEFAULTS = {"PickCube-v1": "PickCube-v1-diffusion", "PushCube-v1": "PushCube-v1-diffusion",
            "StackCube-v1": "StackCube-v1-diffusion", "FetchPick-v1": "FetchPick-v1-flow",
            "FetchOpen-v1": "FetchOpen-v1-flow", "Pendulum-v1": "Pendulum-v1-sac",
            "PutCubeOnPlatePixels-v1": "PutCubeOnPlate-v1-pixel-flow"}


def default_checkpoint(env_id: str) -> str:
    if env_id not in DEFAULTS:
        raise KeyError(f"no shipped checkpoint for {env_id!r}; shipped: {available_checkpoints()}")
    return DEFAULTS[env_id]


def _register_policy_classes() -> None:
    """Imports the modeling modules, which registers each class in ``eve_gym.policies.modeling.POLICY_CLASSES``."""
    from eve_gym.policies.diffusion import modeling_diffusion  # noqa: F401, PLC0415  keeps diffusers, torch off eve-eval --help (+5); (registers "diffusion")
    from eve_gym.policies.flow_matching import modeling_flow_matching  # noqa: F401, PLC0415  keeps torch off eve-report --help; (registers "flow_matching")


def get_policy_class(policy_type: str):
    """The generative policy class of a ``config.json`` ``policy_type`` ("diffusion", "flow_matching").

    Example:
        >>> get_policy_class("flow_matching").__name__
        'FlowMatchingPolicy'
    """
    from eve_gym.policies.modeling import POLICY_CLASSES, CheckpointError  # noqa: PLC0415  keeps torch off eve-report --help

    _register_policy_classes()
    if policy_type not in POLICY_CLASSES:
        raise CheckpointError(f"unknown policy_type {policy_type!r}; known: {sorted(POLICY_CLASSES)}")
    return POLICY_CLASSES[policy_type]


def load_policy(name_or_path: str, *, accept_modified_weights: bool = False):
    """A shipped checkpoint by name (``"PickCube-v1-diffusion"``), a checkpoint folder by path, or a
    policy server by url (``"ws://host:port"``: a :class:`~eve_gym.policies.remote.RemoteChunkPolicy`,
    see ``docs/remote_policy.md``; options as a query string, ``ws://host:port?timeout_s=5``).

    A folder's weights are checked against the SHA-256 its ``card.json`` records
    (:func:`eve_gym.policies.cards.verify_weights`); ``accept_modified_weights=True`` loads changed
    weights anyway (logged), for local experiments.

    Raises:
        eve_gym.policies.modeling.CheckpointError: missing files, shapes that do not match, or weights
            that differ from their card's SHA-256.
        eve_gym.policies.remote.RemotePolicyError: the server cannot be reached.
    """
    if str(name_or_path).startswith("scripted:"):  # a SimplerEnv-style task's scripted expert (no weights)
        from eve_gym.policies.scripted import scripted_policy  # noqa: PLC0415  keeps mani_skill off eve-eval --help (+5)

        return scripted_policy(str(name_or_path)[len("scripted:"):])
    if str(name_or_path).startswith(("ws://", "wss://")):
        from eve_gym.policies.remote import RemoteChunkPolicy  # noqa: PLC0415  keeps torch, msgpack off eve-eval --help (+5)

        return RemoteChunkPolicy(str(name_or_path))
    from eve_gym.policies.modeling import CheckpointError  # noqa: PLC0415  keeps torch off eve-report --help

    path = Path(name_or_path)
    if not path.is_dir():
        path = CHECKPOINT_DIR / name_or_path
    if not path.is_dir():
        raise CheckpointError(f"no checkpoint {name_or_path!r}: not a folder, and not among the shipped "
                              f"checkpoints {available_checkpoints()}")
    policy = _load_folder(path)

    verify_weights(path, accept_modified=accept_modified_weights)  # NOTE: after the load's own, clearer checks
    return policy


def _load_folder(path: Path):
    from eve_gym.policies.modeling import GenerativeChunkPolicy  # noqa: PLC0415  keeps torch off eve-report --help

    if '"type": "sb3"' in (path / "config.json").read_text() if (path / "config.json").is_file() else False:
        from eve_gym.policies.sb3 import load_sb3_policy  # noqa: PLC0415  keeps torch, stable_baselines3 off eve-eval --help (+5); an SB3 agent saved as safetensors + JSON

        return load_sb3_policy(path)
    if (path / "vision.json").is_file():  # a pixel-conditioned policy (eve_gym.policies.vision)
        from eve_gym.policies.vision import load_pixel_policy  # noqa: PLC0415  keeps diffusers, torch off eve-eval --help (+5)

        return load_pixel_policy(path)
    _register_policy_classes()
    return GenerativeChunkPolicy.from_pretrained(path)
