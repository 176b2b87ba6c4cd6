"""One evaluation worker: builds each (task, arm) runtime once, runs one episode per job, counts faults.

The same code runs in this process (``--workers 1``), in ``multiprocessing`` workers and in Ray actors
(:mod:`eve_gym.eval.ray_executor`): :func:`_init_worker` once per process, :func:`_job` per episode.
With ``--num-envs B`` > 1 a job is a group of episodes of one (task, arm) (:func:`group_jobs`), run B
at a time in one batched stack (:func:`eve_gym.eval.runner.run_batch`); :func:`_job` then returns
their records as a list (or hands each to ``emit`` as it ends).
"""
from __future__ import annotations

import collections
import gc
import logging

import torch

from eve_gym.eval.pool import episode_started
from eve_gym.eval.runner import ArmRuntime, run_batch, run_episode
from eve_gym.runs import make_record
from eve_gym.verifiers.client import fault_kind
from eve_gym.wrappers import CandidateSampling, GuidedIncorporation, VerifierEnsemble
from eve_gym.wrappers._util import find_wrapper

__all__ = ["PRELOAD", "close_runtimes", "group_jobs"]

logger = logging.getLogger(__name__)

#: what a job imports (this module, then what building a runtime imports on demand: both policy families,
#: guidance, the task signals, the legibility view): an :class:`~eve_gym.eval.pool.EpisodePool`'s fork server
#: imports them once, and each worker starts from them (~5 s of CPU saved per worker started)
PRELOAD = (
    "eve_gym.eval.worker",
    "eve_gym.policies.diffusion.modeling_diffusion",
    "eve_gym.policies.flow_matching.modeling_flow_matching",
    "eve_gym.ops.guidance",
    "eve_gym.tasks.signals",
    "eve_gym.verifiers.legibility",
)


_RUNTIMES: dict = {}
_CFG = None
_FROZE = False  # this module froze the heap (gc.freeze) and unfreezes it in close_runtimes


def _init_worker(cfg, threads: int) -> None:
    global _CFG
    torch.set_num_threads(threads)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    _CFG = cfg
    _freeze_heap()


def _freeze_heap() -> None:
    """Moves the objects alive now (the imported modules: ~450k objects) out of the garbage collector's scans.

    ManiSkill's env calls ``gc.collect()`` at every reconfiguration (``_clear``), i.e. at every reset of an
    evaluation, which rebuilds the scene; a full collection over the imported stack costs ~0.2 s (10% of a
    steered PickCube evaluation's time). After ``gc.freeze()`` it scans only what was created since (envs,
    policies, episodes). Done once, after a collection, and only where nothing else froze the heap;
    :func:`close_runtimes` unfreezes it.
    """
    global _FROZE
    if not _FROZE and gc.get_freeze_count() == 0:
        gc.collect()
        gc.freeze()
        _FROZE = True


class _FaultCounter:
    """Stands in for the verifier ensemble's audit log: counts each abstention by kind and env row, then forwards.

    ``by_row[b]`` counts the faults of env row ``b`` (the call's ``meta["env_idx"]``), so that with
    ``--num-envs B`` each episode's record carries its own row's faults; ``counts`` is their total.
    """

    def __init__(self, inner) -> None:
        self.inner = inner
        self.by_row: dict[int, collections.Counter] = collections.defaultdict(collections.Counter)

    @property
    def counts(self) -> collections.Counter:
        """Every row's faults, summed (kind -> n)."""
        return sum(self.by_row.values(), collections.Counter())

    def record(self, output, meta=None):
        kind = fault_kind(output)
        if kind is not None:
            self.by_row[int((meta or {}).get("env_idx", 0))][kind] += 1
        return self.inner.record(output, meta) if self.inner is not None else None


def _instrument(rt) -> None:
    """Hooks fault counters into a built runtime (the verifier ensemble's audit slot)."""

    ens = find_wrapper(rt.env, VerifierEnsemble)
    if ens is not None and not isinstance(ens.audit, _FaultCounter):
        ens.audit = _FaultCounter(ens.audit)


def _episode_faults(rt, row: int | None = None) -> dict[str, int]:
    """The counted faults (verifier abstentions by kind, non-finite policy chunks) of env row ``row``'s episode
    (every row's when None); the verifier counts read are reset (the non-finite counts are the wrappers'
    per-row episode counters, reset with the row)."""

    faults: collections.Counter = collections.Counter()
    ens = find_wrapper(rt.env, VerifierEnsemble)
    if ens is not None and isinstance(ens.audit, _FaultCounter):
        by_row = ens.audit.by_row
        for b in list(by_row) if row is None else [row]:
            faults.update(by_row.pop(b, {}))
    for wrapper, attr in ((CandidateSampling, "num_nonfinite_candidates"),
                          (GuidedIncorporation, "num_nonfinite_guided")):
        w = find_wrapper(rt.env, wrapper)
        counts = getattr(w, attr) if w is not None and hasattr(w, attr) else None
        n = 0 if counts is None else int(counts.sum() if row is None else counts.reshape(-1)[row])
        if n:
            faults[attr[4:]] = n
    return {k: int(v) for k, v in sorted(faults.items()) if v}


def _attach_faults(rt, rec: dict, row: int | None = None) -> dict:
    """Moves the faults counted since the last call (env row ``row``'s, at ``--num-envs`` > 1) into ``rec`` (not
    into an error record); counting never costs an episode."""
    try:
        faults = _episode_faults(rt, row)
    except Exception:  # noqa: BLE001 - counting must never cost an episode
        logger.exception("could not read the fault counters")
        faults = {}
    if faults and not rec.get("error"):
        rec["faults"] = faults
        logger.warning("episode %s/%s/%d: counted faults %s", rec["task"], rec["arm"], rec["episode_id"], faults)
    return rec


def group_jobs(jobs: list[tuple], size: int) -> list[tuple]:
    """Per-episode jobs ``(task, arm, episode, video)`` as groups ``(task, arm, (episodes...), (videos...))``
    of at most ``size`` episodes of one (task, arm), in the order given."""
    groups: dict[tuple, list] = collections.defaultdict(list)
    for task, arm, ep, video in jobs:
        groups[(task, arm)].append((ep, video))
    out = []
    for (task, arm), items in groups.items():
        for i in range(0, len(items), size):
            part = items[i:i + size]
            out.append((task, arm, tuple(e for e, _ in part), tuple(v for _, v in part)))
    return out


def _runtime(task: str, arm_idx: int):
    """The (task, arm) runtime of this process (rebuilt if broken), or the error message of its build."""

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
            _RUNTIMES.pop(key, None)
            logger.error("building %s/%s failed: %s: %s", task, _CFG.arms[arm_idx].name, type(e).__name__, e)
            return f"building the arm failed: {type(e).__name__}: {e}"
    return rt


def _group_job(job, emit=None) -> list[dict]:
    """A group of episodes in one batched stack; rebuilds the runtime and goes on after a failure."""

    task, arm_idx, episodes, videos = job
    queue = list(episodes)
    vids = {e: v for e, v in zip(episodes, videos) if v is not None}
    out: list[dict] = []
    give = out.append if emit is None else emit

    def with_faults(rt):
        def one(rec, row):  # the faults of the env row the episode ran in, read before the row is reset
            give(_attach_faults(rt, rec, row))
        return one

    while queue:  # run_batch consumes the queue; after a failure the rest runs on a rebuilt runtime
        rt = _runtime(task, arm_idx)
        if isinstance(rt, str):
            for ep in queue:
                give(make_record(arm=_CFG.arms[arm_idx].name, task=task, episode_id=ep, seed=_CFG.seed + ep, error=rt))
            break
        _episode_faults(rt)  # drop counts left over from a previous (crashed) batch
        run_batch(rt, queue, videos=vids, emit=with_faults(rt))
    return out


def _prepare(job):
    """Builds (or rebuilds a broken) runtime of the job's (task, arm); returns None, or the error record of a
    build that failed."""
    task, arm_idx, episode_id, _ = job
    rt = _runtime(task, arm_idx)
    if not isinstance(rt, str):
        return None

    return make_record(arm=_CFG.arms[arm_idx].name, task=task, episode_id=episode_id, seed=_CFG.seed + episode_id,
                       error=rt)


def _job(job, emit=None):
    if isinstance(job[2], tuple):  # a group of episodes (--num-envs > 1)
        return _group_job(job, emit)
    task, arm_idx, episode_id, video = job
    failed = _prepare(job)
    if failed is not None:
        return failed
    rt = _RUNTIMES[(task, arm_idx)]
    episode_started()  # --episode-timeout-s counts the episode from here (the build had a limit of its own)
    _episode_faults(rt)  # drop counts left over from a previous (crashed) episode
    return _attach_faults(rt, run_episode(rt, episode_id, video_path=video))


def close_runtimes() -> None:
    """Closes and forgets every runtime this process built (the end of a run), and unfreezes the heap it froze."""
    global _FROZE
    for rt in _RUNTIMES.values():
        try:
            rt.close()
        except Exception:  # noqa: BLE001
            logger.exception("closing a runtime failed")
    _RUNTIMES.clear()
    if _FROZE:
        gc.unfreeze()
        _FROZE = False
