"""Asks the verifiers, concurrently, when the monitor triggers, and aggregates their answers."""
from __future__ import annotations

import asyncio
import copy
import logging
import time
from collections.abc import Callable, Mapping, Sequence

import gymnasium as gym
import numpy as np
import torch

from eve_gym.keys import CANDIDATES, STAC, VERIFIERS, claim
from eve_gym.ops.aggregation import aggregate
from eve_gym.seeding import Reseedable, reseed_all
from eve_gym.vector import row_seeds
from eve_gym.verifiers.base import VerifierInput, VerifierOutput, abstain, aclose_clients
from eve_gym.wrappers._util import find_wrapper, reset_index, row_env, row_info, set_timing
from eve_gym.wrappers.stac_monitor import STACMonitor

__all__ = ["VerifierEnsemble", "intervention_log"]

logger = logging.getLogger(__name__)


class VerifierEnsemble(gym.Wrapper):
    """On a trigger, builds each env's verifier input, queries all verifiers concurrently, aggregates.

    Inputs (camera images rendered on demand, camera parameters, decoded candidate paths, the
    primitive mapper, privileged state for an oracle) come from ``context_fn(env, env_idx, info)``,
    normally :func:`eve_gym.verifiers.inputs.make_context_fn`'s; images are rendered only at
    interventions. All (env, verifier) calls of one replan run concurrently in one event loop, so an
    ensemble costs its slowest verifier, not the sum. The answers are blended by
    :func:`eve_gym.ops.aggregation.aggregate` with per-verifier ``weights``; if every verifier
    abstains there is no reference and the base policy's chunk is executed (a counted *fallback*).
    Any failure (timeout, HTTP error, refused connection, bad JSON, invalid choice, an exception in
    a verifier or in ``context_fn``, an answer that is not a VerifierOutput or whose trajectory is
    not (H, A)) is a counted, logged abstention, never a crash.

    Reads:
        info["eve"]["stac"]["triggered"] (B,) bool; info["eve"]["candidates"]["chunks"] (B, K, H, A).
    Writes:
        info["eve"]["verifiers"]: ``choice`` (B, J) long (-1 = abstain / not asked);
        ``reference`` (B, H, A) float (NaN where ``_reference`` is False); ``mask`` (B, H, A) bool;
        ``_reference`` (B,) bool; ``fallback`` (B,) bool; ``num_calls``, ``num_abstentions``,
        ``num_fallbacks`` (B,) long. info["eve"]["timing"]["verify_s"]. ``last_outputs``: the
        VerifierOutputs of the last replan (attribute, for logging and videos). ``intervention_log``:
        per env, one dict per replan at which the verifiers were asked since its reset (attribute;
        :func:`intervention_log`): ``replan`` (0 = after reset), ``phase`` (``phase_fn`` of the
        state; None without one), ``choice`` (verifier name -> choice label, None = abstained),
        ``reference`` (bool; False = fallback) and ``z_nominal`` (RMS distance, env action units,
        between the reference and candidate 0 over the reference's mask; None without reference).
    Spaces:
        unchanged.

    Example:
        >>> from eve_gym.testing import FakeChunkEnv, ScriptedPolicy
        >>> from eve_gym.wrappers import CandidateSampling, ChunkExecution, STACMonitor
        >>> from eve_gym.verifiers.base import VerifierOutput
        >>> class Pick0:
        ...     name, uses_candidates = "first", True
        ...     async def averify(self, inp):
        ...         return VerifierOutput("first", inp.candidates[0], choice=0, choice_label="0")
        >>> def ctx(env, b, info):
        ...     c = info["eve"]["candidates"]["chunks"][b].numpy()
        ...     return VerifierInput("reach the origin", {}, {}, np.zeros(7), "fake", -np.ones(2),
        ...                          np.ones(2), candidates=c)
        >>> p = ScriptedPolicy(chunk_size=4, n_action_steps=2)
        >>> env = ChunkExecution(FakeChunkEnv(), chunk_size=4, n_action_steps=2)
        >>> env = STACMonitor(CandidateSampling(env, p, num_candidates=4), threshold=0.0,
        ...                   n_action_steps=2, triggers=("always",))
        >>> env = VerifierEnsemble(env, [Pick0()], context_fn=ctx)
        >>> _, info = env.reset(seed=0)
        >>> info["eve"]["verifiers"]["_reference"].tolist(), info["eve"]["verifiers"]["num_calls"].tolist()
        ([True], [1])

    Change logs:
        v0.1.0: added.
        v0.1.0: an answer that is not a VerifierOutput, or not (H, A), is that verifier's abstention.
        v0.1.0: ``intervention_log`` (phase, choices, reference-to-nominal distance per intervention).
        v0.1.0: ``reset(seed=...)`` re-seeds every verifier that has ``reseed`` (eve_gym.seeding).
        v0.2.0: the STACMonitor inside is found by type; input-build errors are kept apart from the inputs.
    """

    def __init__(self, env: gym.Env, verifiers: Sequence, *, context_fn: Callable,
                 weights: Mapping[str, float] | None = None, timeout_s: float = 120.0,
                 audit=None, use_nominal_for_undefined: bool = False,
                 phase_fn: Callable[[dict], str] | None = None) -> None:
        if not verifiers:
            raise ValueError("`verifiers` must name at least one verifier")
        names = [v.name for v in verifiers]
        if len(set(names)) != len(names):
            raise ValueError(f"verifier names must be unique, got {names}")
        weights = dict(weights) if weights is not None else {n: 1.0 for n in names}
        missing = [n for n in names if n not in weights]
        if missing:
            raise ValueError(f"`weights` has no entry for {missing}; got {sorted(weights)}")
        if timeout_s <= 0:
            raise ValueError(f"`timeout_s` must be > 0, got {timeout_s}")
        if find_wrapper(env, STACMonitor) is None:
            raise TypeError("VerifierEnsemble must wrap a stack that contains STACMonitor (it reads "
                            "info['eve']['stac']['triggered'])")
        super().__init__(env)
        self.verifiers, self.names, self.weights = list(verifiers), names, weights
        self.context_fn, self.timeout_s, self.audit = context_fn, timeout_s, audit
        self.use_nominal_for_undefined = use_nominal_for_undefined
        # NOTE: for the diagnosis log only; by default the phase an oracle verifier scores by
        oracle = next((v.target_fn for v in self.verifiers if callable(getattr(v, "target_fn", None))), None)
        self.phase_fn = phase_fn or (None if oracle is None else (lambda state: oracle(state)[2]))
        b = self.num_envs = int(getattr(env.unwrapped, "num_envs", 1))
        self.num_calls = torch.zeros(b, dtype=torch.long)
        self.num_abstentions = torch.zeros(b, dtype=torch.long)
        self.num_fallbacks = torch.zeros(b, dtype=torch.long)
        self.last_outputs: dict[int, list[VerifierOutput]] = {}
        self.intervention_log: list[list[dict]] = [[] for _ in range(b)]
        self._replan = torch.zeros(b, dtype=torch.long)
        self._last_inputs: dict = {}
        # one set of verifiers per env row, so each episode's random answers come from its own stream;
        # rows > 0 are shallow copies (they share clients and target functions, reseed rebinds the rng)
        self.row_verifiers = [self.verifiers] + [
            [copy.copy(v) if isinstance(v, Reseedable) else v for v in self.verifiers] for _ in range(b - 1)]

    def reset(self, *, seed=None, options=None):
        idx = reset_index(options, self.num_envs)
        if seed is not None:  # every verifier's random stream is a function of its row's episode seed
            for i, s in zip(idx.tolist(), row_seeds(seed, len(idx))):
                reseed_all(self.row_verifiers[i], s)
        obs, info = self.env.reset(seed=seed, options=options)
        for t in (self.num_calls, self.num_abstentions, self.num_fallbacks):
            t[idx] = 0
        for i in idx.tolist():
            self.intervention_log[i] = []
        self._replan -= 1  # NOTE: _verify counts a replan for every row; a partial reset moved only idx
        self._replan[idx] = -1
        self._verify(info)
        return obs, info

    def step(self, action):
        obs, reward, term, trunc, info = self.env.step(action)
        self._verify(info)
        return obs, reward, term, trunc, info

    # ------------------------------------------------------------------
    def _verify(self, info: dict) -> None:
        t0 = time.perf_counter()
        eve = info["eve"]
        chunks = eve[CANDIDATES]["chunks"]
        b, _, h, a = chunks.shape
        j = len(self.verifiers)
        choice = torch.full((b, j), -1, dtype=torch.long)
        reference = torch.full((b, h, a), float("nan"))
        mask = torch.zeros((b, h, a), dtype=torch.bool)
        has_ref = torch.zeros(b, dtype=torch.bool)
        triggered = eve[STAC]["triggered"].bool()
        self.last_outputs = {}
        envs = triggered.nonzero().reshape(-1).tolist()
        if envs:
            results = self._run_all(envs, info)
            for env_i, outputs in results.items():
                self.last_outputs[env_i] = outputs
                self.num_calls[env_i] += len(outputs)
                self.num_abstentions[env_i] += sum(o.abstained for o in outputs)
                for jj, o in enumerate(outputs):
                    choice[env_i, jj] = o.choice if not o.abstained else -1
                nominal = chunks[env_i, 0].numpy() if self.use_nominal_for_undefined else None
                try:
                    ref, m = aggregate(outputs, self.weights, nominal=nominal)
                except ValueError as e:  # e.g. a verifier returned a wrongly shaped trajectory
                    logger.warning("aggregation failed for env %d: %s", env_i, e)
                    ref, m = None, None
                if ref is not None:
                    reference[env_i] = torch.as_tensor(ref, dtype=torch.float32)
                    mask[env_i] = torch.as_tensor(m, dtype=torch.bool)
                    has_ref[env_i] = bool(mask[env_i].any())
                self.intervention_log[env_i].append(self._log_entry(env_i, outputs, chunks, reference, mask, has_ref))
        self._replan += 1
        fallback = triggered & ~has_ref
        self.num_fallbacks += fallback.long()
        if bool(fallback.any()):
            logger.info("verifier fallback to the base policy for envs %s", fallback.nonzero().reshape(-1).tolist())
        claim(info, VERIFIERS, {"choice": choice, "reference": reference, "mask": mask, "_reference": has_ref,
                                "fallback": fallback, "num_calls": self.num_calls.clone(),
                                "num_abstentions": self.num_abstentions.clone(),
                                "num_fallbacks": self.num_fallbacks.clone()}, writer="VerifierEnsemble")
        set_timing(info, "verify_s", time.perf_counter() - t0)

    def _log_entry(self, env_i, outputs, chunks, reference, mask, has_ref) -> dict:
        """One ``intervention_log`` entry (see the class docstring)."""
        phase = None
        inp = self._last_inputs.get(env_i)
        if self.phase_fn is not None and inp is not None:
            try:
                phase = str(self.phase_fn(inp.state))
            except Exception:  # noqa: BLE001 - the log must not end an evaluation
                logger.debug("phase_fn failed for env %d", env_i, exc_info=True)
        z_nominal = None
        if bool(has_ref[env_i]):
            m = mask[env_i].float()
            d2 = ((reference[env_i].nan_to_num(0.0) - chunks[env_i, 0].float()) ** 2 * m).sum() / m.sum()
            z_nominal = round(float(d2.sqrt()), 5)
        return {"replan": int(self._replan[env_i]) + 1, "phase": phase,
                "choice": {n: None if o.abstained else o.choice_label for n, o in zip(self.names, outputs)},
                "reference": bool(has_ref[env_i]), "z_nominal": z_nominal}

    def _run_all(self, envs: list[int], info: dict) -> dict[int, list[VerifierOutput]]:
        shape = tuple(info["eve"][CANDIDATES]["chunks"].shape[2:])
        inputs: dict[int, VerifierInput | None] = {}
        errors: dict[int, str] = {}  # env -> why its input could not be built
        for env_i in envs:
            try:
                u, j = row_env(self.env.unwrapped, env_i)
                inputs[env_i] = self.context_fn(u, j, info if j == env_i else row_info(info, env_i))
                if j != env_i and isinstance(getattr(inputs[env_i], "meta", None), dict):
                    inputs[env_i].meta["env_idx"] = env_i
            except Exception as e:  # noqa: BLE001 - a broken context must not end the evaluation
                logger.exception("building the verifier input for env %d failed", env_i)
                inputs[env_i] = None
                errors[env_i] = f"{type(e).__name__}: {e}"
        self._last_inputs = inputs

        async def one(v, inp: VerifierInput | None, err: str | None) -> VerifierOutput:
            if inp is None:
                return abstain(v.name, "error", error=f"no verifier input: {err}")
            t = time.perf_counter()
            try:
                out = await asyncio.wait_for(v.averify(inp), self.timeout_s)
                return _checked(out, v.name, shape, time.perf_counter() - t)
            except asyncio.TimeoutError:
                return abstain(v.name, "error", error=f"timed out after {self.timeout_s} s",
                               latency_s=time.perf_counter() - t)
            except Exception as e:  # noqa: BLE001
                logger.exception("verifier %s raised", v.name)
                return abstain(v.name, "error", error=f"{type(e).__name__}: {e}", latency_s=time.perf_counter() - t)

        async def run() -> list[list[VerifierOutput]]:
            try:
                return list(await asyncio.gather(*[
                    asyncio.gather(*[one(v, inputs[e], errors.get(e)) for v in self.row_verifiers[e]])
                    for e in envs]))
            finally:
                await aclose_clients(self.verifiers)  # the row copies share these clients

        outs = asyncio.run(run())
        results = {e: list(o) for e, o in zip(envs, outs)}
        if self.audit is not None:
            for e, outputs in results.items():
                inp = inputs[e]
                meta = dict(inp.meta) if inp is not None else {"env_idx": e}
                for o in outputs:
                    try:
                        self.audit.record(o, meta)
                    except OSError:
                        logger.exception("could not write the verifier audit record")
        return results


def _checked(out, name: str, shape: tuple[int, ...], latency_s: float) -> VerifierOutput:
    """``out`` if it is a usable answer; otherwise an abstention saying what was wrong with it."""
    if not isinstance(out, VerifierOutput):
        return abstain(name, "error", error=f"returned {type(out).__name__}, not a VerifierOutput",
                       latency_s=latency_s)
    if not out.abstained and np.shape(out.trajectory) != shape:
        return abstain(name, "error", error=f"trajectory must be {shape}, got {np.shape(out.trajectory)}",
                       latency_s=out.latency_s, raw_reply=out.raw_reply, prompt=out.prompt)
    return out


def intervention_log(env: gym.Env, b: int = 0) -> list[dict]:
    """Env ``b``'s per-intervention log since its last reset ([] for a stack without verifiers)."""
    try:
        log = env.get_wrapper_attr("intervention_log")
    except AttributeError:
        return []
    return [dict(e, choice=dict(e["choice"])) for e in log[b]]
