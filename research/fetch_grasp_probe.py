"""Why Fetch grasps fail under a shift: the gripper's tilt and offset when the TCP is closest to the cube (CPU).

Runs a Fetch policy unsteered (``--policy``, default the task's shipped checkpoint) on ``--task`` for
``--episodes`` seeds from ``--seed`` and prints, per episode: success, whether the cube was ever
grasped, the smallest TCP-to-cube distance, the gripper's tilt from pointing straight down (the angle
of the gripper link's x axis, the approach axis the expert aligns with -z, to the world's -z) and the
horizontal offset at that step; then the medians for successes and failures.

    .venv/bin/python research/fetch_grasp_probe.py --task FetchPick-v1@qpos1.0 --episodes 20
"""

from __future__ import annotations

import argparse
import collections

import numpy as np
import torch

from eve_gym.ops.rotations import rotate
from eve_gym.policies.factory import load_policy
from eve_gym.tasks.adapters import make_task_env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="FetchPick-v1@qpos1.0")
    ap.add_argument("--policy", default=None)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    env_id = args.task.partition("@")[0]
    policy = load_policy(args.policy or f"eve_gym/checkpoints/{env_id}-flow")
    meta = policy.metadata
    task, env = make_task_env(args.task, meta.control_mode, render_mode=None)
    u = env.unwrapped
    rows = []
    for ep in range(args.episodes):
        seed = args.seed + ep
        g = torch.Generator().manual_seed(seed)
        obs, _ = env.reset(seed=seed, options={"reconfigure": True})
        hist = collections.deque([obs] * meta.n_obs_steps, maxlen=meta.n_obs_steps)
        best, ever_grasp, success, done = (np.inf, 0.0, 0.0), False, False, False
        while not done:
            chunk = policy.sample(torch.stack(list(hist), dim=1), 1, generator=g)[:, 0]
            for a in chunk[:, meta.action_offset : meta.action_offset + meta.n_action_steps].unbind(1):
                obs, _, term, trunc, info = env.step(a)
                hist.append(obs)
                tcp = u.agent.tcp.pose
                p, cube = tcp.p[0].numpy(), u.cube.pose.p[0].numpy()
                d = float(np.linalg.norm(p - cube))
                if d < best[0]:
                    approach = rotate(tcp.q[0].numpy(), np.array([1.0, 0.0, 0.0]))  # the gripper link's x axis
                    tilt = np.degrees(np.arccos(np.clip(-approach[2], -1, 1)))
                    best = (d, float(tilt), float(np.linalg.norm(p[:2] - cube[:2])))
                ever_grasp |= bool(u.agent.is_grasping(u.cube)[0])
                success |= bool(info["success"][0])
                if bool(term.any()) or bool(trunc.any()):
                    done = True
                    break
        rows.append((seed, success, ever_grasp, *best))
        print(
            f"seed {seed}: success {int(success)} grasped {int(ever_grasp)} closest {best[0] * 100:.1f} cm, "
            f"tilt {best[1]:.0f} deg, xy offset {best[2] * 100:.1f} cm",
            flush=True,
        )
    env.close()
    for name, keep in (("successes", True), ("failures", False)):
        sel = [r for r in rows if r[1] == keep]
        if sel:
            med = np.median(np.array([r[3:] for r in sel]), axis=0)
            print(
                f"{name} ({len(sel)}): median closest {med[0] * 100:.1f} cm, tilt {med[1]:.0f} deg, "
                f"xy offset {med[2] * 100:.1f} cm; grasped in {sum(r[2] for r in sel)}"
            )


if __name__ == "__main__":
    main()
