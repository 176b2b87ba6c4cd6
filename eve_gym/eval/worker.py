"""One evaluation worker: builds each (task, arm) runtime once, runs one episode per job, counts faults.

The same code runs in this process (``--workers 1``), in ``multiprocessing`` workers and in Ray actors
(:mod:`eve_gym.eval.ray_executor`): :func:`_init_worker` once per process, :func:`_job` per episode.
"""
from __future__ import annotations

import collections
import logging

from eve_gym.wrappers._util import find_wrapper

__all__ = ["close_runtimes"]

logger = logging.getLogger(__name__)


_RUNTIMES: dict = {}
_CFG = None


def _init_worker(cfg, threads: int) -> None:
    import torch

    global _CFG
    torch.set_num_threads(threads)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    _CFG = cfg


class _FaultCounter:
    """Stands in for the verifier ensemble's audit log: counts each abstention by kind, then forwards."""

    def __init__(self, inner) -> None:
        self.inner, self.counts = inner, collections.Counter()

    def record(self, output, meta=None):
        from eve_gym.verifiers.client import fault_kind

        kind = fault_kind(output)
        if kind is not None:
            self.counts[kind] += 1
        return self.inner.record(output, meta) if self.inner is not None else None


def _instrument(rt) -> None:
    """Hooks fault counters into a built runtime (the verifier ensemble's audit slot)."""
    from eve_gym.wrappers import VerifierEnsemble

    ens = find_wrapper(rt.env, VerifierEnsemble)
    if ens is not None and not isinstance(ens.audit, _FaultCounter):
        ens.audit = _FaultCounter(ens.audit)


def _episode_faults(rt) -> dict[str, int]:
    """This episode's counted faults (verifier abstentions by kind, non-finite policy chunks); resets them."""
    from eve_gym.wrappers import CandidateSampling, GuidedIncorporation, VerifierEnsemble

    faults: dict[str, int] = {}
    ens = find_wrapper(rt.env, VerifierEnsemble)
    if ens is not None and isinstance(ens.audit, _FaultCounter):
        faults.update(ens.audit.counts)
        ens.audit.counts.clear()
    for wrapper, attr in ((CandidateSampling, "num_nonfinite_candidates"),
                          (GuidedIncorporation, "num_nonfinite_guided")):
        w = find_wrapper(rt.env, wrapper)
        n = int(getattr(w, attr).sum()) if w is not None and hasattr(w, attr) else 0
        if n:
            faults[attr[4:]] = n
    return {k: int(v) for k, v in sorted(faults.items())}


def _prepare(job):
    """Builds (or rebuilds a broken) runtime of the job's (task, arm); returns None, or the error record of a
    build that failed."""
    from eve_gym.eval.runner import ArmRuntime

    task, arm_idx, episode_id, _ = job
    key = (task, arm_idx)
    rt = _RUNTIMES.get(key)
    if rt is None or getattr(rt, "broken", False):
        if rt is not None:
            try:
                rt.close()
            except Exception:  # noqa: BLE001
                pass
        try:
            rt = _RUNTIMES[key] = ArmRuntime(task, _CFG.arms[arm_idx], _CFG, _CFG.out)
            _instrument(rt)
        except Exception as e:  # noqa: BLE001 - a broken env build is recorded, not raised
            from eve_gym.eval.records import make_record
            _RUNTIMES.pop(key, None)
            logger.error("building %s/%s failed: %s: %s", task, _CFG.arms[arm_idx].name, type(e).__name__, e)
            return make_record(arm=_CFG.arms[arm_idx].name, task=task, episode_id=episode_id,
                               seed=_CFG.seed + episode_id, error=f"building the arm failed: {type(e).__name__}: {e}")
    return None


def _job(job):
    from eve_gym.eval.pool import episode_started
    from eve_gym.eval.runner import run_episode

    task, arm_idx, episode_id, video = job
    failed = _prepare(job)
    if failed is not None:
        return failed
    rt = _RUNTIMES[(task, arm_idx)]
    episode_started()  # --episode-timeout-s counts the episode from here (the build had a limit of its own)
    _episode_faults(rt)  # drop counts left over from a previous (crashed) episode
    rec = run_episode(rt, episode_id, video_path=video)
    try:
        faults = _episode_faults(rt)
    except Exception:  # noqa: BLE001 - counting must never cost an episode
        logger.exception("could not read the fault counters")
        faults = {}
    if faults and not rec.get("error"):
        rec["faults"] = faults
        logger.warning("episode %s/%s/%d: counted faults %s", task, rec["arm"], episode_id, faults)
    return rec


def close_runtimes() -> None:
    """Closes and forgets every runtime this process built (the end of a run)."""
    for rt in _RUNTIMES.values():
        try:
            rt.close()
        except Exception:  # noqa: BLE001
            logger.exception("closing a runtime failed")
    _RUNTIMES.clear()
