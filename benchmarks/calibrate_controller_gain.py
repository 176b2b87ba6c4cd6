"""Measure the realised-command gains of ManiSkill3's Panda delta controllers (CPU sim).

Prints, per control mode and seed, the least-squares gain, the cosine between commanded and
realised steps, and the 8-step TCP endpoint error of the gain model, next to the constants that
``eve_gym.ops.ee_control`` and ``eve_gym.robots.panda`` ship (``EE_DELTA_POS_GAIN``, ``JOINT_DELTA_POS_GAIN``).

Usage::

    python benchmarks/calibrate_controller_gain.py --num-episodes 20 --steps 40 --seeds 0 100
"""

from __future__ import annotations

import argparse
import time

from eve_gym.robots.controller_gain import calibrate_ee_gain, calibrate_joint_gain
from eve_gym.robots.panda import EE_DELTA_POS_GAIN, JOINT_DELTA_POS_GAIN


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default="PickCube-v1")
    parser.add_argument("--num-episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 100])
    args = parser.parse_args()
    print(f"shipped: EE_DELTA_POS_GAIN={EE_DELTA_POS_GAIN}, JOINT_DELTA_POS_GAIN={JOINT_DELTA_POS_GAIN}")
    for mode in ("pd_ee_delta_pos", "pd_ee_delta_pose", "pd_joint_delta_pos"):
        for seed in args.seeds:
            start = time.perf_counter()
            kwargs = dict(num_episodes=args.num_episodes, steps=args.steps, seed=seed)
            if mode == "pd_joint_delta_pos":
                r = calibrate_joint_gain(args.env_id, **kwargs)
            else:
                r = calibrate_ee_gain(args.env_id, mode, **kwargs)
            print(
                f"{mode:20s} seed {seed:4d}: gain {r['gain']:.4f} cosine {r['cosine']:.4f} "
                f"8-step error median {1e3 * r['median_error_m']:.1f} mm max {1e3 * r['max_error_m']:.1f} mm "
                f"({r['num_steps']} steps, {time.perf_counter() - start:.1f} s)"
            )


if __name__ == "__main__":
    main()
