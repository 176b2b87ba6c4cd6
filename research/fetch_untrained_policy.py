"""Writes an untrained (random-weight) FetchPick-v1 diffusion policy folder, for pipeline smoke checks only.

Same dims and layout as ``eve-train --env-id FetchPick-v1 --control-mode pd_joint_delta_pos`` (chunk 16,
8 executed rows, 2 observations, qvel dropped), normalisers fitted on random data; no training, no demos.
Its actions are noise: use it to check that a Fetch evaluation runs end to end, never for a result.

    .venv/bin/python research/fetch_untrained_policy.py outputs/fetch_verifiers_smoke/untrained_policy
"""
from __future__ import annotations

import sys
import types

import torch

from eve_gym.training.train import TrainConfig, _build, _env_facts


def main(out: str) -> None:
    torch.set_num_threads(1)
    cfg = TrainConfig(env_id="FetchPick-v1", control_mode="pd_joint_delta_pos", policy_type="diffusion",
                      max_episode_steps=200, down_dims=(32, 64, 128), chunk_size=16, n_action_steps=8, n_obs_steps=2,
                      num_inference_steps=10, drop_qvel=True, out=out)
    facts = _env_facts(cfg)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(64, 2, facts["obs_dim_raw"], generator=g)
    act = torch.rand(64, 16, 13, generator=g) * 2 - 1
    policy = _build(cfg, facts, types.SimpleNamespace(obs=obs, actions=act))
    policy.save_pretrained(out)
    print("wrote", out, policy.metadata)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: fetch_untrained_policy.py OUT_FOLDER")
    main(sys.argv[1])
