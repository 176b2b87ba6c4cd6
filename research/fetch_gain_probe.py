"""Measures how much of a Fetch ``pd_joint_delta_pos`` command each channel realises (CPU, ~20 s).

For the arm (shoulder pan), the torso, the base's forward velocity and its yaw rate: from FetchPick-v1
(seed 1) after 5 steps holding the head and torso, 8 steps of one constant command on that row; prints
the realised fraction of the commanded motion after each step (cumulative), beside what
:class:`eve_gym.robots.fetch_decoder.FetchGains` models. These are the numbers in fetch_decoder's doc.

    .venv/bin/python research/fetch_gain_probe.py
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

import eve_gym.tasks.fetch_home  # noqa: F401  (registers the envs)
from eve_gym.robots.fetch_decoder import CALIBRATED, integrate_chain
from eve_gym.robots.fetch_kinematics import FetchKinematics, chain_qpos
from eve_gym.tasks.fetch_home import REST_QPOS


def hold(q: np.ndarray) -> np.ndarray:
    a = np.zeros(13, np.float32)
    a[8:11] = np.clip((REST_QPOS[[4, 6, 3]] - q[[4, 6, 3]]) / 0.1, -1, 1)
    a[7] = 1
    return a


def main() -> None:
    torch.set_num_threads(1)
    env = gym.make("FetchPick-v1", obs_mode="state", control_mode="pd_joint_delta_pos", sim_backend="cpu")
    u, kin = env.unwrapped, FetchKinematics()
    # (name, action row, command, measure(q0, q1) -> moved, commanded per step, chain index)
    probes = (("arm (shoulder pan)", 0, 0.5, lambda q0, q1: q1[5] - q0[5], 0.05, 4),
              ("torso", 10, -0.5, lambda q0, q1: q1[3] - q0[3], -0.05, 3),
              ("base forward", 11, 0.3, lambda q0, q1: (q1[:2] - q0[:2]) @ [np.cos(q0[2]), np.sin(q0[2])], 0.015, None),
              ("base yaw", 12, 0.3, lambda q0, q1: q1[2] - q0[2], 0.3 * 3.14 * 0.05, 2))
    for name, row, val, moved, per_step, idx in probes:
        env.reset(seed=1)
        for _ in range(5):
            env.step(torch.as_tensor(hold(u.agent.robot.get_qpos()[0].numpy()))[None])
        q0 = u.agent.robot.get_qpos()[0].numpy().astype(np.float64)
        real, chunk = [], []
        for t in range(8):
            a = hold(u.agent.robot.get_qpos()[0].numpy())
            a[row] = val
            chunk.append(a)
            env.step(torch.as_tensor(a)[None])
            real.append(moved(q0, u.agent.robot.get_qpos()[0].numpy().astype(np.float64)) / (per_step * (t + 1)))
        qs = integrate_chain(chain_qpos(q0), np.stack(chunk) * (np.arange(13) == row), kin, CALIBRATED)
        if idx is None:
            model = [(qs[t + 1, :2] - qs[0, :2]) @ [np.cos(q0[2]), np.sin(q0[2])] for t in range(8)]
        else:
            model = [qs[t + 1, idx] - qs[0, idx] for t in range(8)]
        model = [m / (per_step * (t + 1)) for t, m in enumerate(model)]
        print(f"{name:20s} measured {np.round(real, 2).tolist()}")
        print(f"{'':20s} modelled {np.round(model, 2).tolist()}")
    env.close()


if __name__ == "__main__":
    main()
