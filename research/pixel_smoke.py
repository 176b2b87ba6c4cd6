"""Training smoke run of a pixel-conditioned policy on SimplerEnv-style rgb demos (docs/simpler.md).

    nice -n 10 python research/pixel_smoke.py --budget-s 90 --episodes 2

Records ``--demos`` rgb expert demos of ``--env`` (``eve-demos --obs-mode rgb``; kept if present under
``--demo-dir``), trains :class:`eve_gym.policies.vision.PixelDiffusionPolicy` (or flow matching) for
``--budget-s`` CPU seconds, saves it under ``--out``, times one K = 40 replan, and runs
``--episodes`` closed-loop episodes on the task's ``...Pixels-v1`` id through ChunkExecution (the
steering stack's observation path). A smoke run: it checks that the pieces fit and measures their
cost, not success. The checkpoint runs in ``eve-eval --tasks PutCubeOnPlatePixels-v1@<variant>
--policy outputs/pixel_smoke``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="PutCubeOnPlate-v1")
    p.add_argument("--demos", type=int, default=20)
    p.add_argument("--demo-dir", default="outputs/simpler_demos")
    p.add_argument("--policy-type", default="diffusion", choices=["diffusion", "flow_matching"])
    p.add_argument("--budget-s", type=float, default=90.0, help="training CPU seconds")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--out", default="outputs/pixel_smoke")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)

    from eve_gym.policies.vision import fit_normalizers, make_pixel_policy
    from eve_gym.tasks.simpler_scene import pixel_id
    from eve_gym.training.dataset import load_pixel_demos
    from eve_gym.training.demos import generate_demos

    t0 = time.process_time()
    files = generate_demos(a.env, a.demos, ["pd_ee_delta_pos"], a.demo_dir, obs_mode="rgb")
    demo_cpu = time.process_time() - t0
    data, layout = load_pixel_demos(files, n_obs_steps=2, chunk_size=16, num_demos=a.demos)
    obs_n, act_n = fit_normalizers(data, layout)
    policy = make_pixel_policy(layout, policy_type=a.policy_type, env_id=pixel_id(a.env),
                               control_mode="pd_ee_delta_pos",
                               action_dim=4, action_low=[-1.0] * 4, action_high=[1.0] * 4, n_obs_steps=2,
                               chunk_size=16, n_action_steps=8, down_dims=[32, 64, 128],
                               encoder={"feature_dim": 64, "channels": 16, "num_keypoints": 16},
                               obs_normalizer=obs_n, action_normalizer=act_n)
    params = sum(p.numel() for p in policy.parameters())
    enc_params = sum(p.numel() for p in policy.image_encoder.parameters())
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3, weight_decay=1e-6)
    g = torch.Generator().manual_seed(0)
    losses, it, c0 = [], 0, time.process_time()
    policy.train()
    while time.process_time() - c0 < a.budget_s:
        idx = torch.randint(0, len(data), (a.batch,), generator=g)
        loss = policy.compute_loss(data.obs[idx], data.actions[idx], generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        it += 1
    train_cpu = time.process_time() - c0
    policy.eval()
    policy.save_pretrained(a.out)

    from eve_gym.envs import make_env
    from eve_gym.wrappers.chunk_execution import ChunkExecution

    env = ChunkExecution(make_env(pixel_id(a.env), control_mode="pd_ee_delta_pos", max_episode_steps=160),
                         chunk_size=16, n_action_steps=8, action_offset=1, n_obs_steps=2)
    c1 = time.process_time()
    env.reset(seed=1000)
    chunks = policy.sample(env.obs_history, 40, generator=torch.Generator().manual_seed(0))
    replan_cpu = time.process_time() - c1
    results = []
    for ep in range(a.episodes):
        env.reset(seed=1000 + ep)
        ok, grasped, c2 = False, False, time.process_time()
        for _ in range(20):  # 20 replans x 8 steps = the 160-step horizon
            chunk = policy.sample(env.obs_history, 1, generator=torch.Generator().manual_seed(ep))[:, 0]
            _, _, term, trunc, info = env.step(chunk)
            ok |= bool(info["success"][0])
            grasped |= bool(info["ever_grasped"][0])
            if bool(term[0] or trunc[0]):
                break
        results.append({"seed": 1000 + ep, "success": ok, "ever_grasped": grasped,
                        "cpu_s": round(time.process_time() - c2, 2)})
    env.close()
    k = max(1, len(losses) // 10)
    summary = {"env": a.env, "policy_type": a.policy_type, "demos": data.num_episodes, "windows": len(data),
               "layout": layout.to_dict(), "params": params, "encoder_params": enc_params,
               "demo_cpu_s": round(demo_cpu, 1), "iterations": it, "batch": a.batch,
               "train_cpu_s": round(train_cpu, 1), "ms_per_iteration_cpu": round(1000 * train_cpu / max(it, 1), 1),
               "loss_first_10pct": round(sum(losses[:k]) / k, 4), "loss_last_10pct": round(sum(losses[-k:]) / k, 4),
               "replan_K40_cpu_s": round(replan_cpu, 3), "chunks": list(chunks.shape), "episodes": results,
               "checkpoint": a.out}
    Path(a.out, "smoke.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
