"""``eve-demos``: demonstrations where ``eve-train`` looks (:mod:`eve_gym.training.demos`)."""

from __future__ import annotations

import argparse
import logging

from eve_gym.training import demos

__all__ = ["main"]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="eve-demos", description=demos.__doc__.splitlines()[0])
    p.add_argument("--env", action="append", required=True, help="ManiSkill env id (repeatable)")
    p.add_argument("--num", type=int, default=200, help="successful demos per env")
    p.add_argument(
        "--control-mode", action="append", default=None, help="controller(s) to convert to (default pd_ee_delta_pos)"
    )
    p.add_argument("--out", default="demos")
    p.add_argument("--num-procs", type=int, default=2)
    p.add_argument("--seed-offset", type=int, default=0, help="first seed (Fetch expert demos)")
    p.add_argument(
        "--obs-mode",
        default="state",
        choices=["state", "rgb"],
        help="recorded observations of scripted-expert demos (SimplerEnv-style tasks: rgb adds the policy camera)",
    )
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for env_id in a.env:
        modes = a.control_mode or (["pd_joint_delta_pos"] if env_id.startswith("Fetch") else ["pd_ee_delta_pos"])
        for path in demos.generate_demos(env_id, a.num, modes, a.out, a.num_procs, a.seed_offset, obs_mode=a.obs_mode):
            print(path)


if __name__ == "__main__":
    main()
