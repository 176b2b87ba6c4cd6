"""How far the executed TCP path strays from the decoded one, on the Fetch expert's own chunks (CPU).

For each seed, the scripted expert runs ``--steps`` steps of FetchPick-v1 (or ``--env``); its actions
are cut into ``--chunk``-row chunks, each decoded from the qpos at its start with the calibrated model
and with the commanded targets (:mod:`eve_gym.robots.fetch_decoder`), and compared with the TCP the
simulator reached after every row. Prints the per-chunk max error's median / 90th percentile / max.

    .venv/bin/python research/fetch_decoder_error.py --seeds 5
"""
from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch

import eve_gym.tasks.adapters  # noqa: F401  (registers the envs)
from eve_gym.robots.fetch_decoder import CALIBRATED, COMMANDED, FetchPathDecoder
from eve_gym.robots.fetch_kinematics import FetchKinematics
from eve_gym.tasks.fetch_expert import FetchExpert


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="FetchPick-v1")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=160)
    ap.add_argument("--chunk", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(1)
    env = gym.make(args.env, obs_mode="state", control_mode="pd_joint_delta_pos", sim_backend="cpu")
    u, kin = env.unwrapped, FetchKinematics()
    decoders = {"calibrated": FetchPathDecoder(CALIBRATED, kin), "commanded": FetchPathDecoder(COMMANDED, kin)}
    errs: dict[str, list[float]] = {k: [] for k in decoders}
    moved = []

    def tcp() -> np.ndarray:
        return u.agent.tcp.pose.p[0].numpy().astype(np.float64)

    def qpos() -> np.ndarray:
        return u.agent.robot.get_qpos()[0].numpy().astype(np.float64)

    for seed in range(args.seeds):
        env.reset(seed=seed)
        expert = FetchExpert(env)
        rows, tcps, q0 = [], [tcp()], qpos()
        for _ in range(args.steps):
            a = expert.act()
            env.step(a)
            rows.append(a[0].numpy())
            tcps.append(tcp())
            if len(rows) == args.chunk:
                root = u.agent.robot.pose.raw_pose[0].numpy()
                for name, dec in decoders.items():
                    path = dec(np.stack(rows)[None], None, q0, root)[0]
                    errs[name].append(float(np.linalg.norm(path - np.stack(tcps), axis=-1).max()))
                moved.append(float(np.linalg.norm(tcps[-1] - tcps[0])))
                rows, tcps, q0 = [], [tcp()], qpos()
    env.close()
    print(f"{args.env}, seeds 0..{args.seeds - 1}, {args.steps} expert steps each, {len(moved)} chunks of "
          f"{args.chunk} rows; TCP moved per chunk: median {np.median(moved):.3f} m")
    for name, e in errs.items():
        e = np.array(e)
        print(f"  {name:10s} max error per chunk: median {np.median(e):.4f} m, p90 {np.quantile(e, 0.9):.4f} m, "
              f"max {e.max():.4f} m")


if __name__ == "__main__":
    main()
