"""Trains the shipped SB3 example agent (SAC on Pendulum-v1) and saves it as safetensors + JSON.

The checkpoint is never pickled: ``model.policy``'s tensors go to ``model.safetensors`` and what is
needed to rebuild the policy (algorithm, env id, net_arch, spaces) to ``config.json``;
:func:`eve_gym.policies.sb3.load_sb3_checkpoint` rebuilds it.

    nice -n 10 .venv/bin/python examples/train_sb3.py --out eve_gym/checkpoints/Pendulum-v1-sac

Seed 0, 12000 env steps, net_arch [64, 64]: a few minutes on one CPU core.
"""
from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from stable_baselines3 import SAC

from eve_gym.policies.sb3 import save_sb3_checkpoint


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env-id", default="Pendulum-v1")
    p.add_argument("--steps", type=int, default=12000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="eve_gym/checkpoints/Pendulum-v1-sac")
    args = p.parse_args()
    torch.set_num_threads(1)
    env = gym.make(args.env_id)
    model = SAC("MlpPolicy", env, learning_rate=1e-3, policy_kwargs={"net_arch": [64, 64]}, seed=args.seed,
                device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.steps)
    save_sb3_checkpoint(model, args.out, env_id=args.env_id,
                        extra={"train": {"steps": args.steps, "seed": args.seed, "learning_rate": 1e-3,
                                         "command": "examples/train_sb3.py",
                                         "wall_s": round(time.perf_counter() - t0, 1)}})
    print(f"saved {args.out} after {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
