"""A minimal closed-loop evaluation of a ChunkPolicy (no steering), used by training and model cards.

The evaluation suite (``eve-eval``) runs the same protocol through the wrapper stack; this loop is
the small, dependency-free version: episode i uses seed ``seed + i``, the scene is reconfigured per
episode, one chunk is sampled per replan and rows [O-1, O-1+n_action_steps) are executed.
"""
from __future__ import annotations

import collections
import logging
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from eve_gym.envs import make_env

__all__ = ["evaluate_policy"]

logger = logging.getLogger(__name__)


@torch.no_grad()
def evaluate_policy(policy, env_id: str, *, num_episodes: int, seed: int, max_episode_steps: int,
                    env_kwargs: dict[str, Any] | None = None, progress: bool = False) -> dict[str, Any]:
    """Runs ``num_episodes`` unsteered episodes; returns per-episode success and lengths."""
    meta = policy.metadata
    env = make_env(env_id, control_mode=meta.control_mode, max_episode_steps=max_episode_steps,
                   render_mode=None, **(env_kwargs or {}))
    successes, at_end, lengths = [], [], []
    it = range(num_episodes)
    if progress:
        it = tqdm(it, desc=f"eval {env_id}", leave=False)
    try:
        for i in it:
            g = torch.Generator().manual_seed(seed + i)
            obs, _ = env.reset(seed=seed + i, options={"reconfigure": True})
            hist = collections.deque([obs] * meta.n_obs_steps, maxlen=meta.n_obs_steps)
            done, ever, steps, last = False, False, 0, False
            while not done:
                chunk = policy.sample(torch.stack(list(hist), dim=1), 1, generator=g)[:, 0]
                rows = chunk[:, meta.action_offset:meta.action_offset + meta.n_action_steps]
                for j in range(rows.shape[1]):
                    obs, _, term, trunc, info = env.step(rows[:, j])
                    hist.append(obs)
                    steps += 1
                    last = bool(info["success"].any())
                    ever |= last
                    if bool(term.any()) or bool(trunc.any()):
                        done = True
                        break
            successes.append(ever)
            at_end.append(last)
            lengths.append(steps)
    finally:
        env.close()
    return {"success_once": successes, "success_at_end": at_end, "lengths": lengths,
            "success_rate": float(np.mean(successes)), "seed": seed, "num_episodes": num_episodes}
