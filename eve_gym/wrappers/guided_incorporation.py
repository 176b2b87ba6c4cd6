"""Replaces the agent's chunk with one steered toward the verifiers' reference when there is one."""
from __future__ import annotations

import logging
import time

import gymnasium as gym
import torch

from eve_gym.keys import CANDIDATES, CHUNK, INCORPORATION, VERIFIERS, claim
from eve_gym.ops.incorporation import (
    average,
    extend_reference,
    masked_rms,
    override,
    select_nearest,
    shift_reference,
)
from eve_gym.wrappers._util import reset_index, row_generators, seed_rows, set_timing

__all__ = ["GuidedIncorporation", "METHODS"]

METHODS = ("guided", "average", "override", "select")

logger = logging.getLogger(__name__)


class GuidedIncorporation(gym.Wrapper):
    """Fuses the aggregated reference z into the executed chunk (EVE's action incorporator).

    The reference computed on the observation the agent is acting on (the last ``reset``/``step``
    info) is applied in the next ``step(chunk)`` to the envs that have one; other envs execute the
    agent's chunk unchanged. A partial reset (``options["env_idx"]``) replaces only the reset rows'
    pending references; the other envs still get theirs applied. Methods:

    * ``"guided"``: re-denoise from fresh noise with guidance toward z (``policy.guided_sample``:
      guided DDIM/DDPM for diffusion, guided Euler for flow matching), ``guidance_scale`` /
      ``guidance_steps``; the noise comes from this wrapper's own generator, so the candidate stream
      of :class:`CandidateSampling` is not shifted by an intervention;
    * ``"average"``: (1 - w) nominal + w z on the entries z defines;
    * ``"override"``: execute z where it is defined;
    * ``"select"``: execute the candidate nearest z (best-of-N).

    Reference hold (``hold`` = h >= 1): an answer keeps guiding the next h replans at which the
    verifiers were not asked, shifted by the steps executed since (``ops.incorporation.shift_reference``:
    with chunks of H rows and n executed per replan, the next replan inherits the last H - n rows).
    A held reference costs no verifier call; a fresh answer replaces it. Pair it with
    ``STACMonitor(min_gap=h)`` to ask at most every h + 1 replans without gaps in the guidance.
    A shifted answer has rows left for ``H / n - 1`` replans only (one with the shipped chunks, H = 16,
    n = 8); ``hold_extend=True`` grows it back to H rows at every held replan from the candidate nearest
    its rows (``ops.incorporation.extend_reference``: the verifier's choice continued by the policy's own
    sample at the new observation), so an answer guides all ``hold`` replans after it.

    Every intervention records the guided sample's largest normalised magnitude and its distance to
    z and to the nominal chunk; a sample with ``max_abs > divergence_threshold`` (normalised units;
    the demos span [-1, 1] and a sample converging to an out-of-range z reaches ~3.4) counts as
    diverged
    (divergence is silent once the env clips actions). A steered chunk with a NaN or inf entry (a
    policy fault) is caught, logged and counted in ``num_nonfinite``: that env executes its nominal
    chunk instead, and the replan does not count as an intervention.

    Reads:
        info["eve"]["verifiers"]: ``reference``, ``mask``, ``_reference``; info["eve"]["candidates"];
        info["eve"]["chunk"]["obs_history"] (B, O, D), what the guided re-denoising conditions on.
    Writes:
        info["eve"]["incorporation"] (about the chunk just executed): ``applied`` (B,) bool;
        ``ref_distance``, ``nominal_distance``, ``max_abs`` (B,) float (NaN where not applied);
        ``diverged`` (B,) bool; ``held`` (B,) bool (the reference applied was a held one);
        ``num_interventions`` (held ones included), ``num_held``, ``num_diverged``, ``num_nonfinite`` (B,) long.
        info["eve"]["timing"]["incorporate_s"].
    Spaces:
        unchanged.

    Example:
        >>> from eve_gym.testing import FakeChunkEnv, ScriptedPolicy
        >>> from eve_gym.wrappers import (CandidateSampling, ChunkExecution, STACMonitor,
        ...                               VerifierEnsemble, nominal_chunk)
        >>> from eve_gym.verifiers.base import VerifierInput, VerifierOutput
        >>> class Zero:
        ...     name, uses_candidates = "zero", False
        ...     async def averify(self, inp):
        ...         return VerifierOutput("zero", np.zeros((4, 2), np.float32), choice=0)
        >>> import numpy as np
        >>> ctx = lambda env, b, info: VerifierInput("", {}, {}, np.zeros(7), "fake", -np.ones(2), np.ones(2))
        >>> p = ScriptedPolicy(chunk_size=4, n_action_steps=2)
        >>> env = ChunkExecution(FakeChunkEnv(), chunk_size=4, n_action_steps=2)
        >>> env = STACMonitor(CandidateSampling(env, p, num_candidates=4), threshold=0.0,
        ...                   n_action_steps=2, triggers=("always",))
        >>> env = GuidedIncorporation(VerifierEnsemble(env, [Zero()], context_fn=ctx), p, method="override")
        >>> _, info = env.reset(seed=0)
        >>> _, _, _, _, info = env.step(nominal_chunk(info))
        >>> info["eve"]["incorporation"]["applied"].tolist(), info["action"].abs().max().item()
        ([True], 0.0)

    Change logs:
        v0.1.0: added.
        v0.1.0: a partial reset keeps the other envs' pending references.
        v0.1.0: a non-finite steered chunk falls back to the nominal chunk (``num_nonfinite``).
        v0.2.0: ``hold``: an answer keeps guiding the next replans, shifted (``held``, ``num_held``).
        v0.2.0: the observation history is read from ``info["eve"]["chunk"]`` (the contract).
        v0.4.0: one generator per env row, seeded from the row's episode seed (+ 7919).
        v0.5.0: ``hold_extend``: a held answer is grown back to H rows from the nearest fresh candidate.
    """

    def __init__(self, env: gym.Env, policy, *, method: str = "guided", guidance_scale: float = 1.0,
                 guidance_steps: int | None = None, average_weight: float = 0.5,
                 divergence_threshold: float = 5.0, hold: int = 0, hold_extend: bool = False, seed: int = 0,
                 batched_rows: bool = False) -> None:
        if method not in METHODS:
            raise ValueError(f"`method` must be one of {METHODS}, got {method!r}")
        if method == "guided" and not callable(getattr(policy, "guided_sample", None)):
            raise TypeError(f"`method='guided'` needs a policy with a denoiser (guided_sample); "
                            f"{type(policy).__name__} has none: use 'average', 'override' or 'select'")
        if guidance_scale < 0:
            raise ValueError(f"`guidance_scale` must be >= 0, got {guidance_scale}")
        if not 0 <= average_weight <= 1:
            raise ValueError(f"`average_weight` must be in [0, 1], got {average_weight}")
        if isinstance(hold, bool) or not isinstance(hold, int) or hold < 0:
            raise ValueError(f"`hold` must be an int >= 0, got {hold!r}")
        if hold_extend and not hold:
            raise ValueError("`hold_extend=True` extends a held answer: it needs `hold` >= 1")
        if not env.has_wrapper_attr("verifiers"):
            raise TypeError("GuidedIncorporation must wrap a stack that contains VerifierEnsemble")
        super().__init__(env)
        self.policy, self.method = policy, method
        self.guidance_scale, self.guidance_steps = float(guidance_scale), guidance_steps
        self.average_weight, self.divergence_threshold = average_weight, divergence_threshold
        self.hold, self.hold_extend, self.batched_rows = hold, bool(hold_extend), batched_rows
        self.shift = int(env.get_wrapper_attr("n_action_steps")) if hold else 0
        b = self.num_envs = int(getattr(env.unwrapped, "num_envs", 1))
        self.generators = row_generators(seed, b, offset=7919)
        self.num_interventions = torch.zeros(b, dtype=torch.long)
        self.num_held = torch.zeros(b, dtype=torch.long)
        self.held_age = torch.full((b,), hold + 1, dtype=torch.long)  # replans since the held answer
        self.num_diverged = torch.zeros(b, dtype=torch.long)
        self.num_nonfinite_guided = torch.zeros(b, dtype=torch.long)
        self._pending: dict | None = None

    @property
    def generator(self) -> torch.Generator:
        """Row 0's generator (the only one at B = 1)."""
        return self.generators[0]

    def reset(self, *, seed=None, options=None):
        idx = reset_index(options, self.num_envs)
        if seed is not None:
            seed_rows(self.generators, seed, idx, lambda s: s + 7919)
        obs, info = self.env.reset(seed=seed, options=options)
        self.num_interventions[idx] = 0
        self.num_held[idx] = 0
        self.num_diverged[idx] = 0
        self.num_nonfinite_guided[idx] = 0
        self._remember(info, idx)
        claim(info, INCORPORATION, self._empty(), writer="GuidedIncorporation")
        return obs, info

    def step(self, action):
        t0 = time.perf_counter()
        chunk = torch.as_tensor(action).float().clone()
        if chunk.ndim == 2:
            chunk = chunk[None]
        rec = self._empty()
        p = self._pending
        if p is not None and bool(p["has_ref"].any()):
            idx = p["has_ref"].nonzero().reshape(-1)
            new, max_abs = self._incorporate(chunk[idx], p, idx)
            finite = torch.isfinite(new).all(dim=-1).all(dim=-1)
            if not bool(finite.all()):
                bad = idx[~finite]
                logger.warning("policy fault: the %s chunk of envs %s is NaN/inf; executing the nominal chunk",
                               self.method, bad.tolist())
                self.num_nonfinite_guided[bad] += 1
                idx, new, max_abs = idx[finite], new[finite], max_abs[finite]
            rec["applied"][idx] = True
            rec["held"][idx] = p["held"][idx]
            self.num_held[idx] += p["held"][idx].long()
            rec["ref_distance"][idx] = masked_rms(new, p["reference"][idx], p["mask"][idx])
            rec["nominal_distance"][idx] = masked_rms(new, chunk[idx])
            rec["max_abs"][idx] = max_abs
            div = max_abs > self.divergence_threshold
            rec["diverged"][idx] = div
            self.num_interventions[idx] += 1
            self.num_diverged[idx] += div.long()
            chunk[idx] = new
        t_inc = time.perf_counter() - t0
        obs, reward, term, trunc, info = self.env.step(chunk)
        self._remember(info)
        rec["num_interventions"], rec["num_diverged"] = self.num_interventions.clone(), self.num_diverged.clone()
        rec["num_nonfinite"], rec["num_held"] = self.num_nonfinite_guided.clone(), self.num_held.clone()
        claim(info, INCORPORATION, rec, writer="GuidedIncorporation")
        set_timing(info, "incorporate_s", t_inc)
        return obs, reward, term, trunc, info

    def _incorporate(self, nominal: torch.Tensor, p: dict, idx: torch.Tensor):
        ref, mask = p["reference"][idx].nan_to_num(0.0), p["mask"][idx]
        if self.method == "guided":
            return self._guided(p["obs_history"][idx], ref, mask, idx)
        if self.method == "average":
            new = average(nominal, ref, mask, self.average_weight)
        elif self.method == "override":
            new = override(nominal, ref, mask)
        else:
            cands = p["candidates"][idx]
            new = cands[torch.arange(len(idx)), select_nearest(cands, ref, mask)]
        return new, self._normalised_max(new)

    def _guided(self, hist, ref, mask, idx):
        """Guided re-denoising of rows ``idx``, row ``i`` from its own generator (see CandidateSampling)."""
        gens = [self.generators[i] for i in idx.tolist()]
        kw = {"guidance_scale": self.guidance_scale, "guidance_steps": self.guidance_steps}
        if len(gens) == 1 or (self.batched_rows and getattr(self.policy, "noise_only", False)):
            if len(gens) == 1:
                out = self.policy.guided_sample(hist, ref, mask=mask, generator=gens[0], **kw)
            else:
                m = self.policy.metadata
                noise = torch.cat([torch.randn((1, m.chunk_size, m.action_dim), generator=g) for g in gens])
                out = self.policy.guided_sample(hist, ref, mask=mask, noise=noise, **kw)
            return out.actions.float(), out.max_abs.float()
        outs = [self.policy.guided_sample(hist[i:i + 1], ref[i:i + 1], mask=None if mask is None else mask[i:i + 1],
                                          generator=g, **kw) for i, g in enumerate(gens)]
        return torch.cat([o.actions.float() for o in outs]), torch.cat([o.max_abs.float() for o in outs])

    def _normalised_max(self, chunk: torch.Tensor) -> torch.Tensor:
        m = self.policy.metadata
        low, high = torch.tensor(m.action_low), torch.tensor(m.action_high)
        scale = ((high - low) / 2).clamp_min(1e-8)
        return ((chunk - (high + low) / 2) / scale).abs().amax(dim=(1, 2))

    def _remember(self, info: dict, idx: torch.Tensor | None = None) -> None:
        """Keeps the references of ``info`` for the next step: all rows, or (partial reset) rows ``idx``."""
        v, c = info["eve"][VERIFIERS], info["eve"][CANDIDATES]
        new = {"has_ref": v["_reference"].clone(), "reference": v["reference"].clone(),
               "mask": v["mask"].clone(), "candidates": c["chunks"].clone(),
               "obs_history": info["eve"][CHUNK]["obs_history"],
               "held": torch.zeros(self.num_envs, dtype=torch.bool)}
        if idx is not None:  # a (partial) reset: a new episode holds only its own first answer
            self.held_age[idx] = torch.where(new["has_ref"][idx], 0, self.hold + 1)
        elif self.hold and self._pending is not None:
            self._hold(new)
        if self._pending is None or idx is None or len(idx) == self.num_envs:
            self._pending = new
            return
        for key, value in new.items():
            # NOTE: the other rows keep their pending reference: their observation has not changed.
            self._pending[key] = self._pending[key].clone()
            self._pending[key][idx] = value[idx]

    def _hold(self, new: dict) -> None:
        """Rows of ``new`` with no fresh answer inherit the last one, shifted (at most ``hold`` replans)."""
        p = self._pending
        self.held_age = torch.where(new["has_ref"], torch.zeros_like(self.held_age), self.held_age + 1)
        ref, mask = shift_reference(p["reference"], p["mask"], self.shift)
        use = ~new["has_ref"] & p["has_ref"] & (self.held_age <= self.hold) & mask.flatten(1).any(1)
        if bool(use.any()):
            if self.hold_extend:
                ref[use], mask[use] = extend_reference(new["candidates"][use], ref[use], mask[use])
            new["reference"][use], new["mask"][use] = ref[use], mask[use]
            new["has_ref"] = new["has_ref"] | use
            new["held"] = use

    def _empty(self) -> dict:
        b = self.num_envs
        nan = torch.full((b,), float("nan"))
        return {"applied": torch.zeros(b, dtype=torch.bool), "ref_distance": nan.clone(),
                "nominal_distance": nan.clone(), "max_abs": nan.clone(),
                "diverged": torch.zeros(b, dtype=torch.bool), "held": torch.zeros(b, dtype=torch.bool),
                "num_interventions": self.num_interventions.clone(), "num_diverged": self.num_diverged.clone(),
                "num_nonfinite": self.num_nonfinite_guided.clone(), "num_held": self.num_held.clone()}
