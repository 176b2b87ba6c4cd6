"""Executes an action chunk as consecutive env steps and keeps the observation history."""
from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import torch

from eve_gym.keys import CHUNK, claim
from eve_gym.wrappers._util import as_bool, reset_index, runs_whole_chunk, set_timing

__all__ = ["ChunkExecution"]


class ChunkExecution(gym.Wrapper):
    """Turns a per-step batched env into one that steps a whole chunk (B, H, A) at a time.

    ``step(chunk)`` executes rows ``[action_offset, action_offset + n_action_steps)`` of the chunk
    as consecutive env steps (Diffusion Policy's convention: row ``n_obs_steps - 1`` is "now"),
    sums the rewards, and stops early as soon as any env terminates or truncates, so no env is
    stepped past its episode end; the caller then (partially) resets the finished envs. On an env
    that holds finished rows (:class:`~eve_gym.vector.CPUVectorEnv`) or a batched ManiSkill GPU env
    (``whole_chunk``) it executes the chunk to its end for the rows still going, a finished row's
    history, steps and reward stay as they were at its end, and ``terminated`` / ``truncated`` report
    each row's end within the chunk: every episode then runs the chunks it runs alone. It keeps the
    last ``n_obs_steps`` observations as ``obs_history`` (B, O, D) for the policy, and publishes a
    copy in ``info`` (what CandidateSampling and GuidedIncorporation condition on).

    Reads:
        nothing.
    Writes:
        info["eve"]["chunk"]: ``steps`` (B,) long, env steps executed by this chunk;
        ``replan`` (B,) long, chunks executed this episode; ``obs_history`` (B, O, D) float, the
        last ``n_obs_steps`` observations, oldest first (a copy); ``idle`` (B,) bool, rows whose
        episode had ended before this chunk and that were not reset (``whole_chunk`` only; the
        wrappers above skip them: no candidates, no trigger, no verifier call).
        info["eve"]["timing"]["env_s"]: float.
    Spaces:
        action space becomes Box (B, H, A); observation space unchanged.

    Example:
        >>> from eve_gym.testing import FakeChunkEnv
        >>> env = ChunkExecution(FakeChunkEnv(num_envs=2), chunk_size=4, n_action_steps=2)
        >>> obs, info = env.reset(seed=0)
        >>> obs, r, term, trunc, info = env.step(torch.zeros(2, 4, 2))
        >>> info["eve"]["chunk"]["steps"].tolist(), info["eve"]["chunk"]["obs_history"].shape
        ([2, 2], torch.Size([2, 1, 2]))

    Change logs:
        v0.1.0: added.
        v0.1.0: ``obs_history`` is in ``info["eve"]["chunk"]`` (the contract), not only an attribute.
        v0.4.0: ``whole_chunk``: on an env that can go on with the other rows, a chunk runs to its end.
    """

    def __init__(self, env: gym.Env, *, chunk_size: int, n_action_steps: int, action_offset: int = 0,
                 n_obs_steps: int = 1) -> None:
        for name, v in (("chunk_size", chunk_size), ("n_action_steps", n_action_steps),
                        ("n_obs_steps", n_obs_steps)):
            if v < 1:
                raise ValueError(f"`{name}` must be >= 1, got {v}")
        if action_offset < 0:
            raise ValueError(f"`action_offset` must be >= 0, got {action_offset}")
        if action_offset + n_action_steps > chunk_size:
            raise ValueError(f"`action_offset + n_action_steps` must be <= `chunk_size`, got "
                             f"{action_offset} + {n_action_steps} > {chunk_size}")
        super().__init__(env)
        self.num_envs = int(getattr(env.unwrapped, "num_envs", 1))
        single = getattr(env.unwrapped, "single_action_space", None) or env.action_space
        low = np.broadcast_to(single.low, single.shape[-1:])
        high = np.broadcast_to(single.high, single.shape[-1:])
        self.action_space = gym.spaces.Box(np.broadcast_to(low, (self.num_envs, chunk_size, low.shape[0])),
                                           np.broadcast_to(high, (self.num_envs, chunk_size, low.shape[0])),
                                           dtype=np.float32)
        self.chunk_size, self.n_action_steps = chunk_size, n_action_steps
        self.action_offset, self.n_obs_steps = action_offset, n_obs_steps
        self.obs_history: torch.Tensor | None = None
        self.replan = torch.zeros(self.num_envs, dtype=torch.long)
        self.whole_chunk = runs_whole_chunk(env)
        self.finished = torch.zeros(self.num_envs, dtype=torch.bool)  # ended since its reset (whole_chunk)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        obs = torch.as_tensor(obs).float().reshape(self.num_envs, -1)
        idx = reset_index(options, self.num_envs)
        if self.obs_history is None or len(idx) == self.num_envs:
            self.obs_history = obs[:, None].repeat(1, self.n_obs_steps, 1)
        else:
            self.obs_history[idx] = obs[idx, None].repeat(1, self.n_obs_steps, 1)
        self.replan[idx] = 0
        self.finished[idx] = False
        claim(info, CHUNK, {"steps": torch.zeros(self.num_envs, dtype=torch.long), "replan": self.replan.clone(),
                            "obs_history": self.obs_history.clone(), "idle": self.finished.clone()},
              writer="ChunkExecution")
        return obs, info

    def step(self, action):
        chunk = torch.as_tensor(action).float()
        if chunk.ndim == 2:
            chunk = chunk[None]
        if chunk.shape[:2] != (self.num_envs, self.chunk_size):
            raise ValueError(f"chunk must be ({self.num_envs}, {self.chunk_size}, A), got {tuple(chunk.shape)}")
        rows = chunk[:, self.action_offset:self.action_offset + self.n_action_steps]
        total = torch.zeros(self.num_envs)
        steps = torch.zeros(self.num_envs, dtype=torch.long)
        t0 = time.perf_counter()
        idle = self.finished.clone()  # rows that had ended before this chunk and were not reset
        ended_term = torch.zeros(self.num_envs, dtype=torch.bool)
        ended_trunc = torch.zeros(self.num_envs, dtype=torch.bool)
        for j in range(rows.shape[1]):
            live = ~(ended_term | ended_trunc | idle)
            obs, reward, term, trunc, info = self.env.step(rows[:, j])
            obs = torch.as_tensor(obs).float().reshape(self.num_envs, -1)
            r = torch.as_tensor(reward, dtype=torch.float32).reshape(-1).expand(self.num_envs)
            total += torch.where(live, r, torch.zeros_like(r))
            steps += live.long()
            new = torch.cat([self.obs_history[:, 1:], obs[:, None]], dim=1)
            self.obs_history = torch.where(live[:, None, None], new, self.obs_history)
            term, trunc = as_bool(term, self.num_envs), as_bool(trunc, self.num_envs)
            ended_term |= term & live
            ended_trunc |= trunc & live
            if not self.whole_chunk and bool((term | trunc).any()):
                break
            if self.whole_chunk and bool((ended_term | ended_trunc | idle).all()):
                break
        if self.whole_chunk:  # each row's own end, wherever in the chunk it came
            term = ended_term | (idle & term)
            trunc = ended_trunc | (idle & ~term)  # an idle row reports its end at every chunk
            self.finished |= term | trunc
        self.replan += 1
        claim(info, CHUNK, {"steps": steps, "replan": self.replan.clone(), "obs_history": self.obs_history.clone(),
                            "idle": idle}, writer="ChunkExecution")
        set_timing(info, "env_s", time.perf_counter() - t0)
        return obs, total, term, trunc, info
