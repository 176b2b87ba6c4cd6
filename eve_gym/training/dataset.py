"""Demonstration windows for training chunk policies from ManiSkill3 ``.h5`` trajectories."""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from eve_gym.pixels import PROPRIO_KEYS, PixelLayout

__all__ = ["DemoDataset", "load_demos", "load_pixel_demos", "successful_episodes"]

logger = logging.getLogger(__name__)


@dataclass
class DemoDataset:
    """Every (observation window, action chunk) pair of a set of demos, as tensors.

    Windows follow Diffusion Policy's convention: a chunk of H actions starts at the *oldest* of
    the O conditioning observations (executed rows are [O-1, O-1+n_action_steps)). Before the start
    the first observation and action are repeated; after the end the chunk is padded with zero
    motion deltas and the last gripper command (ManiSkill's DP baseline).

    Attributes:
        obs: (N, O, D_raw) float32.  actions: (N, H, A) float32.  num_episodes: demos used.
    """

    obs: torch.Tensor
    actions: torch.Tensor
    num_episodes: int

    def __len__(self) -> int:
        return self.obs.shape[0]


def _episode_windows(obs: np.ndarray, act: np.ndarray, n_obs: int, horizon: int, gripper_index: int | None):
    t_len = act.shape[0]
    pad_end = np.zeros((horizon, act.shape[1]), np.float32)
    if gripper_index is not None:
        pad_end[:, gripper_index] = act[-1, gripper_index]
    act_p = np.concatenate([np.repeat(act[:1], n_obs - 1, 0), act, pad_end], 0)
    obs_p = np.concatenate([np.repeat(obs[:1], n_obs - 1, 0), obs], 0)
    o_list, a_list = [], []
    for t in range(t_len):  # window whose newest observation is obs[t]
        o_list.append(obs_p[t:t + n_obs])
        a_list.append(act_p[t:t + horizon])
    return np.stack(o_list), np.stack(a_list)


def successful_episodes(files, num_demos: int | None = None):
    """Yields the h5 group of each successful episode of ``files`` (ManiSkill trajectory files), in
    file order then ``traj_<i>`` order, at most ``num_demos`` of them (None: all); the files stay open
    while their groups are read."""
    n = 0
    for f in files:
        try:
            h5file = h5py.File(f, "r")
        except OSError as e:  # a truncated or corrupt file (a demo run killed mid-write): name it, say the fix
            raise ValueError(f"{f}: not a readable HDF5 demo file ({e}); move it away or regenerate it with "
                             "eve-demos") from e
        with h5file as h5:
            for key in sorted(h5.keys(), key=lambda k: int(k.split("_")[-1])):
                if num_demos is not None and n >= num_demos:
                    return
                g = h5[key]
                if "success" in g and not bool(np.asarray(g["success"])[-1]):
                    continue
                yield g
                n += 1


def load_demos(files: list[str | Path], *, n_obs_steps: int, chunk_size: int, num_demos: int | None = None,
               is_grasped_index: int | None = None, gripper_index: int | None = -1) -> DemoDataset:
    """Loads successful demos from ManiSkill trajectory files into training windows.

    Args:
        files: ``.h5`` files written by ``replay_trajectory -o state``.
        n_obs_steps, chunk_size: O and H.
        num_demos: use at most this many episodes (in file order).
        is_grasped_index: index of ``extra/is_grasped`` in the flat state; ManiSkill's replay carries
            the previous episode's value into the first observation of each episode, so it is
            replaced by the second observation's value.
        gripper_index: action dim of the gripper (for end padding), None if none.
    """
    obs_all, act_all, n = [], [], 0
    for g in successful_episodes(files, num_demos):
        obs = np.asarray(g["obs"], dtype=np.float32)
        act = np.asarray(g["actions"], dtype=np.float32)
        if is_grasped_index is not None and obs.shape[0] > 1:
            obs[0, is_grasped_index] = obs[1, is_grasped_index]
        o, a = _episode_windows(obs[:-1], act, n_obs_steps, chunk_size, gripper_index)
        obs_all.append(o)
        act_all.append(a)
        n += 1
    if n == 0:
        raise ValueError(f"no successful demos in {[str(f) for f in files]}")
    logger.info("loaded %d demos, %d windows", n, sum(len(o) for o in obs_all))
    return DemoDataset(torch.from_numpy(np.concatenate(obs_all)), torch.from_numpy(np.concatenate(act_all)), n)


def load_pixel_demos(files, *, n_obs_steps: int, chunk_size: int, camera: str = "policy_camera",
                     num_demos: int | None = None, gripper_index: int | None = -1):
    """Training windows from rgb demos (``eve-demos --obs-mode rgb``): obs are flat pixel observations.

    Returns ``(DemoDataset, PixelLayout)``; windows as :func:`load_demos`.
    """
    obs_all, act_all, n, layout = [], [], 0, None
    for g in successful_episodes(files, num_demos):
        rgb = np.asarray(g[f"obs/sensor_data/{camera}/rgb"])
        prop = np.concatenate([np.asarray(g[f"obs/{k}"], np.float32) for k in PROPRIO_KEYS], axis=1)
        layout = layout or PixelLayout(prop.shape[1], tuple(rgb.shape[1:]), camera)
        flat = np.concatenate([prop, rgb.reshape(rgb.shape[0], -1).astype(np.float32)], axis=1)
        o, a = _episode_windows(flat[:-1], np.asarray(g["actions"], np.float32), n_obs_steps, chunk_size,
                                gripper_index)
        obs_all.append(o)
        act_all.append(a)
        n += 1
    if n == 0:
        raise ValueError(f"no successful rgb demos in {[str(f) for f in files]}")
    data = DemoDataset(torch.from_numpy(np.concatenate(obs_all)), torch.from_numpy(np.concatenate(act_all)), n)
    return data, layout
