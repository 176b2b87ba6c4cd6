"""Samples K candidate chunks from the frozen policy at every replan, in one batched call."""
from __future__ import annotations

import logging
import time

import gymnasium as gym
import torch

from eve_gym.keys import CANDIDATES, CHUNK, EVE, claim
from eve_gym.wrappers._util import reset_index, row_generators, sample_rows, seed_rows, set_timing

__all__ = ["CandidateSampling", "nominal_chunk"]

logger = logging.getLogger(__name__)


def nominal_chunk(info: dict) -> torch.Tensor:
    """The chunk the base policy would execute: candidate ``nominal`` of each env, (B, H, A)."""
    cand = info["eve"][CANDIDATES]
    chunks, nominal = cand["chunks"], cand["nominal"]
    return chunks[torch.arange(chunks.shape[0]), nominal]


class CandidateSampling(gym.Wrapper):
    """Draws ``num_candidates`` chunks for the *current* observation after every reset and step.

    The policy is called once per replan with (B, O, D) history from :class:`ChunkExecution`; its
    K samples go to ``info["eve"]["candidates"]``. The executed nominal chunk is candidate 0 (one of
    the K, not a separate sample as in STAC): the base arm then executes exactly what the monitor
    and the verifiers see, and no extra policy call is spent. The sampler owns a ``torch.Generator``
    reseeded by ``reset(seed=...)``, so candidates replay exactly, and two arms run on the same
    seed draw the same candidates until one of them changes the executed chunk. With B envs there
    is one generator per row, reseeded from that row's episode seed, so an episode's candidates do
    not depend on the other rows: one policy call per row (``batched_rows=True``: one call for all
    rows, each with its own noise, when the policy's noise determines its samples; rounding may
    then differ from the single-env call by ~1e-6). Cost: one batched
    denoising call per replan (DDIM-10, K = 40, 1.2 M-parameter UNet: ~0.1-0.2 s on 2 CPU cores).
    A partial reset (``options["env_idx"]``) samples only the reset rows, in one call; the other
    rows keep the candidates they are acting on.

    A policy fault, a candidate with a NaN or inf entry, is caught, logged and counted: it is
    replaced by the first finite candidate of its env (so the nominal chunk is always finite), and
    when all K are non-finite by the safe action, the centre of the policy's action bounds (no
    motion for the delta controllers used here; zeros when the policy declares no bounds).

    Reads:
        info["eve"]["chunk"]["obs_history"] (B, O, D) from ChunkExecution.
    Writes:
        info["eve"]["candidates"]: ``chunks`` (B, K, H, A) float32 (finite); ``nominal`` (B,) long (0);
        ``num_nonfinite`` (B,) long, non-finite candidates replaced this episode.
        info["eve"]["timing"]["sample_s"]: float.
    Spaces:
        unchanged.

    Example:
        >>> from eve_gym.testing import FakeChunkEnv, ScriptedPolicy
        >>> from eve_gym.wrappers import ChunkExecution
        >>> policy = ScriptedPolicy(chunk_size=4, n_action_steps=2)
        >>> env = CandidateSampling(ChunkExecution(FakeChunkEnv(), chunk_size=4, n_action_steps=2),
        ...                         policy, num_candidates=6)
        >>> obs, info = env.reset(seed=0)
        >>> info["eve"]["candidates"]["chunks"].shape, nominal_chunk(info).shape
        (torch.Size([1, 6, 4, 2]), torch.Size([1, 4, 2]))

    Change logs:
        v0.1.0: added.
        v0.1.0: a partial reset resamples only the reset rows.
        v0.1.0: non-finite candidates are replaced and counted (``num_nonfinite``).
        v0.1.0: the observation history is read from ``info["eve"]["chunk"]`` (the contract).
        v0.4.0: one generator per env row (``generators``), seeded from the row's episode seed.
    """

    def __init__(self, env: gym.Env, policy, *, num_candidates: int = 40, seed: int = 0,
                 batched_rows: bool = False) -> None:
        if num_candidates < 1:
            raise ValueError(f"`num_candidates` must be >= 1, got {num_candidates}")
        if not env.has_wrapper_attr("obs_history"):
            raise TypeError("CandidateSampling must wrap a stack that contains ChunkExecution "
                            "(it reads `obs_history`)")
        if not callable(getattr(policy, "sample", None)):
            raise TypeError(f"`policy` must implement ChunkPolicy.sample, got {type(policy).__name__}")
        super().__init__(env)
        self.policy, self.num_candidates, self.batched_rows = policy, num_candidates, batched_rows
        self.num_envs = int(getattr(env.unwrapped, "num_envs", 1))
        self.generators = row_generators(seed, self.num_envs)
        self.last_chunks: torch.Tensor | None = None
        self.num_nonfinite_candidates = torch.zeros(self.num_envs, dtype=torch.long)

    @property
    def generator(self) -> torch.Generator:
        """Row 0's generator (the only one at B = 1)."""
        return self.generators[0]

    def reset(self, *, seed=None, options=None):
        idx = reset_index(options, self.num_envs)
        if seed is not None:
            seed_rows(self.generators, seed, idx)
        obs, info = self.env.reset(seed=seed, options=options)
        self.num_nonfinite_candidates[idx] = 0
        self._sample(info, None if self.last_chunks is None or len(idx) == self.num_envs else idx)
        return obs, info

    def step(self, action):
        obs, reward, term, trunc, info = self.env.step(action)
        idle = info[EVE][CHUNK].get("idle")
        if idle is not None and bool(idle.any()) and self.last_chunks is not None:
            self._sample(info, (~idle).nonzero().reshape(-1))  # an ended row waiting for its reset: no call
        else:
            self._sample(info)
        return obs, reward, term, trunc, info

    def _sample(self, info: dict, idx: torch.Tensor | None = None) -> None:
        """Samples all rows, or (partial reset) only rows ``idx``, keeping the others' candidates."""
        t0 = time.perf_counter()
        hist = info[EVE][CHUNK]["obs_history"]
        if idx is None:
            chunks = sample_rows(self.policy, hist, self.num_candidates, self.generators,
                                 batched=self.batched_rows).float()
        else:
            chunks = self.last_chunks.clone()
            if len(idx):
                new = sample_rows(self.policy, hist[idx], self.num_candidates,
                                  [self.generators[i] for i in idx.tolist()], batched=self.batched_rows)
                chunks[idx] = new.float()
        chunks = self._finite(chunks)
        self.last_chunks = chunks
        claim(info, CANDIDATES, {"chunks": chunks, "nominal": torch.zeros(self.num_envs, dtype=torch.long),
                                 "num_nonfinite": self.num_nonfinite_candidates.clone()},
              writer="CandidateSampling")
        set_timing(info, "sample_s", time.perf_counter() - t0)

    def _finite(self, chunks: torch.Tensor) -> torch.Tensor:
        """``chunks`` with each non-finite candidate replaced (see the class docstring), counted."""
        bad = ~torch.isfinite(chunks).all(dim=-1).all(dim=-1)  # (B, K)
        if not bool(bad.any()):
            return chunks
        chunks = chunks.clone()
        for b in bad.any(dim=1).nonzero().reshape(-1).tolist():
            good = (~bad[b]).nonzero().reshape(-1)
            chunks[b, bad[b]] = chunks[b, good[0]].clone() if len(good) else self._safe_chunk(chunks.shape[2:])
            self.num_nonfinite_candidates[b] += int(bad[b].sum())
            logger.warning("policy fault: %d of %d candidates of env %d are NaN/inf; replaced by %s", int(bad[b].sum()),
                           chunks.shape[1], b, "a finite candidate" if len(good) else "the safe action")
        return chunks

    def _safe_chunk(self, shape) -> torch.Tensor:
        meta = getattr(self.policy, "metadata", None)
        low, high = getattr(meta, "action_low", None), getattr(meta, "action_high", None)
        if low is None or high is None:
            return torch.zeros(tuple(shape))
        centre = (torch.as_tensor(low, dtype=torch.float32) + torch.as_tensor(high, dtype=torch.float32)) / 2
        return centre.expand(tuple(shape)).clone()
