"""Building ManiSkill3 envs on the CPU, with clear errors for a broken machine (no task registration).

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

__all__ = ["VULKAN_FIX", "MissingAssetError", "RenderingUnavailableError", "build_env", "state_layout"]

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
        from mani_skill.utils.registration import REGISTERED_ENVS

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


def _default_render_backend() -> str:
    import torch

    return "gpu" if torch.cuda.is_available() else "cpu"


def build_env(env_id: str, *, control_mode: str | None = None, obs_mode: str = "state",
             max_episode_steps: int | None = None, render_mode: str | None = "rgb_array",
             sensor_size: int | None = None, **kwargs: Any) -> gym.Env:
    """``gym.make`` a ManiSkill3 env on the CPU backend (one env, batched torch tensors, B = 1).

    Args:
        env_id: registered id, e.g. ``"PickCube-v1"`` or an eve_gym task id.
        control_mode: ManiSkill controller.
        obs_mode: "state" for policies; images are rendered on demand from the sensors.
        max_episode_steps: the horizon; always pass it (registered limits are shorter than demos).
        render_mode: "rgb_array" keeps sensor rendering available on demand.
        sensor_size: square resolution of the sensor cameras (None = the task's default).
        **kwargs: passed to ``gym.make``.

    Raises:
        RenderingUnavailableError, MissingAssetError: with the fix in the message.
    """
    import mani_skill.envs  # noqa: F401  (registers the envs)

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
            return gym.make(env_id, obs_mode=obs_mode, sim_backend="cpu", render_mode=render_mode, **kwargs)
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
