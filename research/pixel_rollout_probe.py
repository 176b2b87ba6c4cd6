"""Why a pixel policy fails: its inputs against the demos', and what it does per replan.

    python research/pixel_rollout_probe.py outputs/train/PutCubeOnPlate-v1-pixel-flow/best \\
        --demos outputs/pix_demos/PutCubeOnPlate-v1/motionplanning/trajectory.rgb.pd_ee_delta_pos.physx_cpu.h5

1. Resets the policy's flat-pixel env with the first demo's seed and compares the observation with the demo's
   first one (proprioception max |diff|, image mean |diff|), replays the demo's actions and checks the success
   and the last observation: a difference here means training and evaluation see different inputs.
2. Rolls the policy out on ``--seeds`` (one sample per replan, as eve-train's evaluation) and prints, per
   replan, the TCP position, the first executed action and the grasp flags.
"""
from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

import h5py
import numpy as np
import torch


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--demos", required=True, help="an rgb demo .h5 (eve-demos --obs-mode rgb)")
    p.add_argument("--seeds", type=int, nargs="+", default=[10000, 10001])
    p.add_argument("--replans", type=int, default=8)
    a = p.parse_args(argv)
    torch.set_num_threads(1)

    from eve_gym.envs import make_env
    from eve_gym.pixels import PROPRIO_KEYS
    from eve_gym.policies.factory import load_policy

    policy = load_policy(a.checkpoint)
    meta = policy.metadata
    env = make_env(meta.env_id, control_mode=meta.control_mode, max_episode_steps=200, render_mode=None)
    episodes = json.loads(Path(a.demos).with_suffix(".json").read_text())["episodes"]
    with h5py.File(a.demos, "r") as f:
        g = f["traj_0"]
        rgb = np.asarray(g[f"obs/sensor_data/{policy.layout.camera}/rgb"])
        prop = np.concatenate([np.asarray(g[f"obs/{k}"]) for k in PROPRIO_KEYS], 1)
        acts = np.asarray(g["actions"])
    P = prop.shape[1]
    obs, _ = env.reset(seed=episodes[0]["episode_seed"], options={"reconfigure": True})
    o = obs[0].numpy()
    print(f"demo seed {episodes[0]['episode_seed']}: first obs proprio max|diff| {np.abs(o[:P] - prop[0]).max():.3g}, "
          f"image mean|diff| {np.abs(o[P:] - rgb[0].reshape(-1)).mean():.3g}")
    for t in range(len(acts)):
        obs, _, _, _, info = env.step(torch.as_tensor(acts[t:t + 1]))
    o = obs[0].numpy()
    print(f"replayed {len(acts)} demo actions: success {bool(info['success'][0])}, last obs proprio max|diff| "
          f"{np.abs(o[:P] - prop[-1]).max():.3g}, image mean|diff| {np.abs(o[P:] - rgb[-1].reshape(-1)).mean():.3g}; "
          f"demo gripper {acts[:, -1].round(0).tolist()}")
    lo, n = meta.action_offset, meta.n_action_steps
    for seed in a.seeds:
        obs, _ = env.reset(seed=seed, options={"reconfigure": True})
        hist = collections.deque([obs] * meta.n_obs_steps, maxlen=meta.n_obs_steps)
        g = torch.Generator().manual_seed(seed)
        for r in range(a.replans):
            rows = policy.sample(torch.stack(list(hist), 1), 1, generator=g)[:, 0, lo:lo + n]
            for j in range(rows.shape[1]):
                obs, _, _, _, info = env.step(rows[:, j])
                hist.append(obs)
            tcp = [round(float(x), 3) for x in env.unwrapped.agent.tcp.pose.p[0]]
            flags = {k: bool(info[k][0]) for k in ("is_src_obj_grasped", "ever_grasped", "success") if k in info}
            print(f"seed {seed} replan {r}: tcp {tcp} first action {[round(float(x), 2) for x in rows[0, 0]]} {flags}")
    env.close()


if __name__ == "__main__":
    main()
