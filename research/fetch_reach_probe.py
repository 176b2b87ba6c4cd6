"""Why Fetch's ``pd_ee_delta_pos`` commands can leave the TCP still (issue 19), measured.

ManiSkill's CPU end-effector controller solves IK (SAPIEN's Pinocchio model of
``fetch_torso_up.urdf``, rooted at ``torso_lift_link``) for the *whole* target pose: the commanded
position plus the current orientation. When IK fails, the controller keeps the start joint targets
(``PDEEPosController.set_action``: ``if self._target_qpos is None: self._target_qpos = self._start_qpos``),
so a failed step moves nothing. Fetch's rest pose has the arm almost straight out along +x
(gripper ~0.96 m ahead of the torso), so a full +x command (+0.1 m per step) is out of reach and
every step fails; smaller or other-direction commands move the TCP normally.

Run: ``.venv/bin/python research/fetch_reach_probe.py`` (one CPU env, ~20 s). Prints, per step size
along +x, whether IK from the rest pose succeeds, and the TCP displacement after 10 steps of a
0.3 command along each axis.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch


def main() -> None:
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.structs import Pose

    env = gym.make("PickCube-v1", robot_uids="fetch", control_mode="pd_ee_delta_pos", obs_mode="state",
                   sim_backend="cpu", render_backend="cpu")
    env.reset(seed=0)
    agent = env.unwrapped.agent
    arm = agent.controller.controllers["arm"]
    kin = arm.kinematics
    q = agent.robot.get_qpos()
    cur = arm.ee_pose_at_base
    print(f"gripper in the torso frame: {cur.p.numpy().round(3).tolist()[0]} m")
    for d in (0.01, 0.05, 0.08, 0.1):
        tgt = Pose.create_from_pq(cur.p + torch.tensor([[d, 0.0, 0.0]]), cur.q)
        _, ok, err = kin.pmodel.compute_inverse_kinematics(
            kin.end_link_idx, tgt.sp, initial_qpos=q[:, kin.pmodel_active_joint_indices].numpy()[0],
            active_qmask=kin.qmask, max_iterations=100)
        print(f"+x {d:.2f} m from rest: IK success={bool(ok)} residual={np.abs(err).max():.4f}")
    for ax, name in enumerate("xyz"):
        for sgn in (1, -1):
            env.reset(seed=0)
            tcp0 = agent.tcp.pose.p.clone()
            a = np.zeros(env.action_space.shape, np.float32)
            a[ax] = 0.3 * sgn
            for _ in range(10):
                env.step(a)
            print(f"10 steps of {'+' if sgn > 0 else '-'}0.3 along {name}: TCP moved "
                  f"{(agent.tcp.pose.p - tcp0).numpy().round(4).tolist()[0]} m")
    env.close()


if __name__ == "__main__":
    main()
