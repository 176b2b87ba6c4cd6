"""Runs an evaluation's episodes on Ray actors; the driver stays the one writer of the run directory.

``eve-eval ... --executor ray [--ray-address ADDR]`` hands the job list that
:func:`eve_gym.eval.evaluate.run_eval` built (already without the episodes a resumed run has recorded)
to :func:`run_on_ray`. Each :class:`EpisodeActor` is a Ray actor that runs the local worker's
code (``eve_gym.eval.worker._job``): it holds one :class:`~eve_gym.eval.runner.ArmRuntime` (env + policy +
steered stack) per (task, arm) it has been given and runs
:func:`~eve_gym.eval.runner.run_episode` on it, so the records are the local executor's, seeds
included. Records come back to the driver, which appends
and fsyncs each one as it arrives (``record``); nothing else writes ``episodes.jsonl``.

A lost actor (its process or node died, or it was killed) fails the episode it was running: the
actor is replaced and the episode is run again, at most ``max_retries`` times, after which an
error record says so. An exception inside an episode is not a lost actor: ``run_episode`` already
records it as an error, and the runtime is rebuilt for the next episode.

Scaling out::

    ray start --head --port 6379                 # on the first machine
    ray start --address HEAD_IP:6379             # on each other machine
    eve-eval --preset table1 --executor ray --ray-address HEAD_IP:6379 --out outputs/table1

Every node needs the same eve_gym install (and checkpoints); videos and verifier audit logs are
written by the actors, so on several machines they land on each actor's own disk under ``--out``.

Example:
    >>> from eve_gym.eval.ray_executor import actor_count
    >>> actor_count(workers=1, cluster_cpus=6.0, jobs=4)
    4

Change logs:
    0.1.0: first version.
"""
from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["EpisodeActor", "actor_count", "run_on_ray"]

logger = logging.getLogger(__name__)

Job = tuple[str, int, int, "str | None"]
"""(task, arm index into ``cfg.arms``, episode id, video path or None), as built by ``run_eval``."""


class EpisodeActor:
    """One Ray actor's body: the local worker process's code, in the actor's own process.

    It runs ``eve_gym.eval.worker._init_worker`` once and ``eve_gym.eval.worker._job`` per episode, so it
    holds one :class:`~eve_gym.eval.runner.ArmRuntime` per (task, arm) it was given, rebuilds a
    broken one, runs :func:`~eve_gym.eval.runner.run_episode` and counts faults exactly as the
    local executor does (each actor is a process of its own: the module's runtime cache is its own).

    Example:
        >>> EpisodeActor.__name__
        'EpisodeActor'
    """

    def __init__(self, cfg, threads: int) -> None:
        from eve_gym.eval import worker

        worker._init_worker(cfg, threads)

    def pid(self) -> int:
        import os

        return os.getpid()

    def run(self, job: Job) -> dict[str, Any]:
        """One episode's record; never raises for env, policy or verifier failures."""
        from eve_gym.eval import worker

        return worker._job(job)


def actor_count(*, workers: int, cluster_cpus: float, jobs: int) -> int:
    """``workers`` actors if more than one was asked for, else one per CPU of the cluster; never more than jobs."""
    n = workers if workers > 1 else max(1, int(cluster_cpus))
    return max(1, min(n, jobs))


def run_on_ray(cfg, jobs: Sequence[Job], record: Callable[[dict[str, Any]], None], *,
               address: str | None = None, max_retries: int = 2,
               on_submit: Callable[[Any, Job, int], None] | None = None) -> dict[str, int]:
    """Runs ``jobs`` on Ray actors and calls ``record(rec)`` in this process for each finished episode.

    Args:
        cfg: the resolved :class:`~eve_gym.eval.config.EvalConfig` (sent to every actor).
        jobs: what to run, in order of submission.
        record: appends one record (the driver is the only writer).
        address: a running cluster (``HOST:PORT`` or ``"auto"``); None uses the cluster this
            process is already connected to, or else starts a new local one with this machine's CPUs.
        max_retries: re-runs of an episode whose actor was lost; then an error record.
        on_submit: called as ``on_submit(actor, job, attempt)`` after each submission (tests use
            it to kill an actor mid-episode).

    Returns:
        Counts: ``episodes`` recorded, ``retries`` made, ``lost`` (episodes recorded as errors
        because their actors kept dying), ``actors`` started.
    """
    if max_retries < 0:
        raise ValueError(f"`max_retries` must be >= 0, got {max_retries}")
    try:
        import ray
        from ray.exceptions import RayActorError
    except ImportError:
        raise SystemExit("eve-eval: --executor ray needs Ray: pip install 'eve_gym[ray]'") from None
    from eve_gym.eval.records import make_record

    stats = {"episodes": 0, "retries": 0, "lost": 0, "actors": 0}
    if not jobs:
        return stats
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"address": address or "local", "log_to_driver": True}
        if address is None:  # a new local cluster on this machine: keep Ray's own footprint small
            kwargs.update(include_dashboard=False, object_store_memory=256 * 1024 ** 2)
        ray.init(**kwargs)
        started = True
    remote = ray.remote(num_cpus=1, max_restarts=0)(EpisodeActor)
    n = actor_count(workers=cfg.workers, cluster_cpus=ray.cluster_resources().get("CPU", 1), jobs=len(jobs))
    logger.info("running %d episodes on %d Ray actors", len(jobs), n)

    def new_actor():
        stats["actors"] += 1
        return remote.remote(cfg, cfg.torch_threads)

    pending = list(reversed(jobs))  # pop() from the end keeps submission order
    attempts: dict[Job, int] = {}
    running: dict[Any, tuple[Any, Job]] = {}  # object ref -> (actor, job)
    idle = [new_actor() for _ in range(n)]

    def submit(actor, job: Job) -> None:
        attempts[job] = attempts.get(job, 0) + 1
        ref = actor.run.remote(job)
        running[ref] = (actor, job)
        if on_submit is not None:
            on_submit(actor, job, attempts[job])

    try:
        while pending or running:
            while pending and idle:
                submit(idle.pop(), pending.pop())
            done, _ = ray.wait(list(running), num_returns=1)
            ref = done[0]
            actor, job = running.pop(ref)
            try:
                rec = ray.get(ref)
            except RayActorError as e:
                task, arm_idx, episode_id, _ = job
                logger.warning("actor lost on %s/%s/%s (attempt %d): %s", task, cfg.arms[arm_idx].name,
                               episode_id, attempts[job], type(e).__name__)
                try:
                    ray.kill(actor, no_restart=True)
                except Exception:  # noqa: BLE001 - it is already gone
                    pass
                idle.append(new_actor())
                if attempts[job] <= max_retries:
                    stats["retries"] += 1
                    pending.append(job)  # next in line
                    continue
                stats["lost"] += 1
                # a group job (--num-envs > 1) holds several episodes: one error record each
                rec = [make_record(arm=cfg.arms[arm_idx].name, task=task, episode_id=ep, seed=cfg.seed + ep,
                                   error=f"Ray actor lost {attempts[job]} times (max_retries={max_retries}): "
                                         f"{type(e).__name__}")
                       for ep in (episode_id if isinstance(episode_id, tuple) else (episode_id,))]
                rec = rec if isinstance(episode_id, tuple) else rec[0]
            else:
                idle.append(actor)
            record(rec)
            stats["episodes"] += 1
    finally:
        for actor in idle + [a for a, _ in running.values()]:
            try:
                ray.kill(actor, no_restart=True)
            except Exception:  # noqa: BLE001
                pass
        if started:
            ray.shutdown()
    return stats
