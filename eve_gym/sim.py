"""Building ManiSkill3 envs (CPU, B CPU envs as one, or the GPU backend), with clear errors for a broken machine.

:func:`build_env` builds an id that is already registered; :func:`eve_gym.envs.make_env` (the public
entry) registers eve_gym's own tasks first. Task code (``eve_gym.tasks``) builds through
:func:`build_env`, so this module never imports the tasks.

Two failures of a bare SAPIEN/ManiSkill set-up are turned into messages that name the fix:
  * no usable Vulkan device (Debian 12's Mesa 22.3 lavapipe lacks VK_KHR_external_semaphore_fd):
    :class:`RenderingUnavailableError`;
  * a missing asset: ManiSkill asks on stdin whether to download it and calls ``exit()`` (status 0)
    when told no; :func:`build_env` refuses to reach that prompt and raises
    :class:`MissingAssetError` naming the asset instead.
"""
from __future__ import annotations

import builtins
import contextlib
import logging
import os
from typing import Any

import gymnasium as gym
import mani_skill.envs  # noqa: F401  (registers ManiSkill's envs)
import torch
from mani_skill.utils.registration import REGISTERED_ENVS

from eve_gym.vector import CPUVectorEnv

__all__ = ["SIM_BACKENDS", "VULKAN_FIX", "MissingAssetError", "RenderingUnavailableError", "build_env",
           "check_backend", "resolve_device", "state_layout"]

#: ``sim_backend`` values: "cpu" (one SAPIEN CPU scene per env; B > 1 as a CPUVectorEnv), "gpu"
#: (ManiSkill's batched PhysX GPU env, num_envs = B in one scene set; needs CUDA)
SIM_BACKENDS = ("cpu", "gpu")
DEVICES = ("cpu", "cuda", "auto")

logger = logging.getLogger(__name__)

VULKAN_FIX = ("SAPIEN found no usable Vulkan device. On Debian 12 install Mesa >= 24.3 lavapipe: add "
              "the bookworm-backports suite and run `apt-get install -y libvulkan1 && apt-get install -y "
              "-t bookworm-backports mesa-vulkan-drivers` (or run `make setup`).")


class RenderingUnavailableError(RuntimeError):
    """SAPIEN could not create a render device (see ``VULKAN_FIX``)."""


class MissingAssetError(RuntimeError):
    """A ManiSkill asset the env needs is not installed (downloads are not possible here)."""


def _asset_ids(env_id: str) -> list[str]:
    try:
        return list(getattr(REGISTERED_ENVS.get(env_id), "asset_download_ids", None) or [])
    except Exception:  # noqa: BLE001 - best effort, only used in an error message
        return []


@contextlib.contextmanager
def _no_asset_prompt(env_id: str):
    """Turn ManiSkill's interactive download prompt into an exception naming the asset."""
    real_input = builtins.input

    def refuse(prompt: str = "") -> str:
        ids = ", ".join(_asset_ids(env_id)) or "see the log line above"
        raise MissingAssetError(
            f"{env_id} needs ManiSkill asset(s) that are not installed: {ids}. Download them where a "
            f"network is available (`python -m mani_skill.utils.download_asset <uid>`) and copy them into "
            f"{os.environ.get('MS_ASSET_DIR', '~/.maniskill/data')}.")

    builtins.input = refuse
    try:
        yield
    finally:
        builtins.input = real_input


def _cuda_available() -> bool:
    return bool(torch.cuda.is_available())  # a CPU build of torch answers without loading CUDA


def check_backend(sim_backend: str = "cpu", device: str = "cpu", num_envs: int = 1) -> None:
    """Raises ``ValueError`` (one line) for a backend, device or batch size this machine cannot run.

    Example:
        >>> check_backend("cpu", "cpu", 4)
        >>> check_backend("tpu")
        Traceback (most recent call last):
        ...
        ValueError: --sim-backend must be one of ('cpu', 'gpu'), got 'tpu'
    """
    if sim_backend not in SIM_BACKENDS:
        raise ValueError(f"--sim-backend must be one of {SIM_BACKENDS}, got {sim_backend!r}")
    if device not in DEVICES:
        raise ValueError(f"--device must be one of {DEVICES}, got {device!r}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"--num-envs must be an int >= 1, got {num_envs!r}")
    if sim_backend == "gpu" and not _cuda_available():
        raise ValueError("--sim-backend gpu needs a CUDA device and a CUDA build of torch; this machine has "
                         "none (use --sim-backend cpu, or install one: `make setup-gpu`)")
    if device == "cuda" and not _cuda_available():
        raise ValueError("--device cuda needs a CUDA device and a CUDA build of torch; this machine has none "
                         "(use --device cpu or auto, or install one: `make setup-gpu`)")


def resolve_device(device: str = "auto") -> str:
    """``"cpu"`` or ``"cuda"``: ``"auto"`` is CUDA where there is one."""
    if device == "auto":
        return "cuda" if _cuda_available() else "cpu"
    return device


def _default_render_backend() -> str:
    return "gpu" if torch.cuda.is_available() else "cpu"


def build_env(env_id: str, *, control_mode: str | None = None, obs_mode: str = "state",
             max_episode_steps: int | None = None, render_mode: str | None = "rgb_array",
             sensor_size: int | None = None, num_envs: int = 1, sim_backend: str = "cpu",
             **kwargs: Any) -> gym.Env:
    """``gym.make`` a ManiSkill3 env: on the CPU backend one env (batched torch tensors, B = 1), or
    ``num_envs`` of them as one :class:`~eve_gym.vector.CPUVectorEnv` (B = ``num_envs``); on the GPU
    backend (``sim_backend="gpu"``) ManiSkill's own batched env with ``num_envs`` envs.

    Args:
        env_id: registered id, e.g. ``"PickCube-v1"`` or an eve_gym task id.
        control_mode: ManiSkill controller.
        obs_mode: "state" for policies; images are rendered on demand from the sensors.
        max_episode_steps: the horizon; always pass it (registered limits are shorter than demos).
        render_mode: "rgb_array" keeps sensor rendering available on demand.
        sensor_size: square resolution of the sensor cameras (None = the task's default).
        num_envs: B, the envs stepped together.
        sim_backend: "cpu" or "gpu" (:data:`SIM_BACKENDS`).
        **kwargs: passed to ``gym.make``.

    Raises:
        RenderingUnavailableError, MissingAssetError: with the fix in the message.
        ValueError: a backend this machine cannot run (:func:`check_backend`), before anything is built.
    """
    check_backend(sim_backend, "cpu", num_envs)
    if sim_backend == "cpu" and num_envs > 1:  # ManiSkill's CPU backend refuses num_envs > 1 in one env
        one = dict(control_mode=control_mode, obs_mode=obs_mode, max_episode_steps=max_episode_steps,
                   render_mode=render_mode, sensor_size=sensor_size)
        return CPUVectorEnv.build(lambda: build_env(env_id, **one, **kwargs), num_envs)
    if sensor_size is not None:
        kwargs.setdefault("sensor_configs", {}).update(width=sensor_size, height=sensor_size)
    if control_mode is not None:
        kwargs["control_mode"] = control_mode
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    # Without a CUDA device ManiSkill falls back to the CPU renderer anyway, but warns at every build
    # (which breaks every progress bar); asking for the CPU renderer up front is the same renderer, quietly.
    kwargs.setdefault("render_backend", _default_render_backend())
    try:
        with _no_asset_prompt(env_id):
            if sim_backend == "gpu":
                kwargs["num_envs"] = num_envs
            return gym.make(env_id, obs_mode=obs_mode, sim_backend=sim_backend, render_mode=render_mode, **kwargs)
    except SystemExit as e:  # ManiSkill's prompt answered "no" elsewhere
        raise MissingAssetError(f"building {env_id} tried to exit ({e.code}): an asset is missing") from None
    except RuntimeError as e:
        if "rendering device" in str(e) or "Vulkan" in str(e) or "vk::" in str(e):
            raise RenderingUnavailableError(f"{VULKAN_FIX} (SAPIEN said: {e})") from e
        raise


def state_layout(env: gym.Env) -> dict[str, slice]:
    """Slices of the flat ``state`` observation, by state-dict key (e.g. ``"agent/qvel"``)."""
    raw = env.unwrapped._get_obs_state_dict(env.unwrapped.get_info())
    out, i = {}, 0

    def walk(d: dict, prefix: str) -> None:
        nonlocal i
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, prefix + k + "/")
            else:
                n = int(v.reshape(v.shape[0], -1).shape[1])
                out[prefix + k] = slice(i, i + n)
                i += n

    walk(raw, "")
    return out
