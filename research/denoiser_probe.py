"""Probe a trained chunk policy on its own training windows: does it reproduce the demos' actions?

    python research/denoiser_probe.py outputs/train/FetchPick-v1-diffusion/best --demos-dir outputs/demos
    python research/denoiser_probe.py outputs/train/PutCubeOnPlate-v1-pixel-diffusion-b/best \\
        --demos-dir outputs/pix_demos600 --windows 64    # a pixel policy: its rgb demos

Prints, on ``--windows`` windows spread over the first ``--num-demos`` successful demos: the sampled chunks'
largest |action| against the demos' (in env units: a policy whose samples leave the demos' range by far is
broken, whatever its loss), their mean absolute error to the demo chunk (in all and per action dim), the spread
of the samples of one window (std over the samples, averaged), and, for a diffusion policy, the
noise-prediction MSE per action dim at several diffusion steps t (at t = T - 1 the noisy sample is almost
pure noise, so predicting it is nearly the identity: a large error there means an under-trained denoiser,
which DDIM's first steps then amplify by 1 / sqrt(alpha_bar)).
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--demos-dir", default="demos")
    p.add_argument("--num-demos", type=int, default=10)
    p.add_argument("--windows", type=int, default=12)
    p.add_argument("--samples", type=int, default=8)
    a = p.parse_args(argv)
    torch.set_num_threads(1)

    from eve_gym.policies.factory import load_policy
    from eve_gym.training.dataset import load_demos
    from eve_gym.training.demos import demo_files

    policy = load_policy(a.checkpoint)
    cfg = policy.config
    pixel = hasattr(policy, "image_encoder")  # a pixel policy (eve-train --obs-mode rgb) reads rgb demos
    env_id = cfg.env_id
    if pixel:  # trained on the rgb demos of the task, evaluated (and named in its config) as its ...Pixels-v1 id
        from eve_gym.tasks.simpler_scene import SIMPLER_IDS, pixel_id

        env_id = {pixel_id(i): i for i in SIMPLER_IDS}.get(env_id, env_id)
    files = demo_files(a.demos_dir, env_id, cfg.control_mode, obs_mode="rgb" if pixel else "state")
    if not files:
        raise SystemExit(f"no {env_id} / {cfg.control_mode} demos under {a.demos_dir}")
    if pixel:
        from eve_gym.training.dataset import load_pixel_demos

        data, _ = load_pixel_demos(files, n_obs_steps=cfg.n_obs_steps, chunk_size=cfg.chunk_size,
                                   num_demos=a.num_demos, gripper_index=cfg.gripper_index)
    else:
        data = load_demos(files, n_obs_steps=cfg.n_obs_steps, chunk_size=cfg.chunk_size, num_demos=a.num_demos,
                          gripper_index=cfg.gripper_index)
    idx = np.linspace(0, len(data) - 1, a.windows).astype(int)
    obs, act = data.obs[idx], data.actions[idx].numpy()
    with torch.no_grad():
        s = policy.sample(obs, a.samples, generator=torch.Generator().manual_seed(0)).numpy()
    out = {"checkpoint": a.checkpoint, "policy_type": cfg.policy_type, "windows": int(len(idx)),
           "demo_abs_max": float(np.abs(act).max()), "sample_abs_max": float(np.abs(s).max()),
           "sample_frac_outside_demo_range": float((np.abs(s) > np.abs(act).max() + 0.05).mean()),
           "mean_abs_error": float(np.abs(s - act[:, None]).mean()),
           "mean_abs_error_per_dim": [round(float(v), 4) for v in np.abs(s - act[:, None]).mean(axis=(0, 1, 2))],
           "sample_spread": float(s.std(axis=1).mean())}
    if cfg.policy_type == "diffusion":
        mse = {}
        with torch.no_grad():
            n = min(1000, len(data))
            cond = policy.encode_obs(data.obs[:n])
            x0 = policy.action_normalizer.normalize(data.actions[:n].float())
            for t in sorted({0, 20, 50, cfg.num_train_timesteps - 1}):
                noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(t))
                tt = torch.full((n,), t)
                pred = policy.net(policy.train_scheduler.add_noise(x0, noise, tt), tt, cond)
                mse[str(t)] = [round(float(v), 3) for v in ((pred - noise) ** 2).mean(dim=(0, 1))]
        out["eps_mse_per_dim_by_t"] = mse
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
