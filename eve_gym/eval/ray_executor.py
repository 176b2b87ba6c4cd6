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
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

from eve_gym.eval import worker
from eve_gym.eval.pool import WorkersCannotStart
from eve_gym.runs import make_record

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

    def __init__(self, cfg, threads: int, job_fn=None) -> None:
        worker._init_worker(cfg, threads)
        self.job_fn = job_fn or worker._job

    def pid(self) -> int:
        return os.getpid()

    def prepare(self, job: Job) -> bool:
        """Builds the job's (task, arm) runtime ahead of :meth:`run` (the episode's clock starts after it)."""

        worker._prepare(job)  # NOTE: a failed build is recorded by run(), which tries again
        return True

    def run(self, job: Job) -> dict[str, Any]:
        """One episode's record; never raises for env, policy or verifier failures."""
        return self.job_fn(job)


def _times(n: int) -> str:
    """``"once"``, ``"3 times"``."""
    return "once" if n == 1 else f"{n} times"


def actor_count(*, workers: int, cluster_cpus: float, jobs: int) -> int:
    """``workers`` actors if more than one was asked for, else one per CPU of the cluster; never more than jobs."""
    n = workers if workers > 1 else max(1, int(cluster_cpus))
    return max(1, min(n, jobs))


def run_on_ray(cfg, jobs: Sequence[Job], record: Callable[[dict[str, Any]], None], *,
               address: str | None = None, max_retries: int = 2,
               on_submit: Callable[[Any, Job, int], None] | None = None,
               job_fn: Callable[[Job], dict[str, Any]] | None = None,
               max_startup_failures: int = 3) -> dict[str, int]:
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
        job_fn: the actors' job function (default ``eve_gym.eval.worker._job``; tests inject faults).
        max_startup_failures: actors in a row that do not start within ``cfg.startup_timeout_s`` (default
            ``cfg.episode_timeout_s``; their imports or ``_init_worker`` hang; each is killed and replaced) before
            the run stops.

    An episode still running ``cfg.episode_timeout_s`` seconds after its submission to a live actor (set) is
    recorded as an error, not retried (a hang is no lost node), and its actor is killed and replaced. An
    actor that is not up within ``cfg.startup_timeout_s`` (default: the same limit; it hangs at start-up) is
    killed and replaced.

    Raises:
        WorkersCannotStart: ``max_startup_failures`` actors in a row hung at start-up.

    Returns:
        Counts: ``episodes`` recorded, ``retries`` made, ``lost`` (episodes recorded as errors
        because their actors kept dying), ``timeouts`` (episodes past the limit), ``actors`` started,
        ``startup_timeouts`` (actors killed before they were up).
    """
    if max_retries < 0:
        raise ValueError(f"`max_retries` must be >= 0, got {max_retries}")
    if max_startup_failures < 1:
        raise ValueError(f"`max_startup_failures` must be >= 1, got {max_startup_failures}")
    try:
        import ray  # noqa: PLC0415  optional extra: ray
        from ray.exceptions import RayActorError, RayTaskError  # noqa: PLC0415  optional extra: ray
    except ImportError:
        raise SystemExit("eve-eval: --executor ray needs Ray: pip install 'eve_gym[ray]'") from None

    stats = {"episodes": 0, "retries": 0, "lost": 0, "timeouts": 0, "actors": 0, "startup_timeouts": 0}
    limit = getattr(cfg, "episode_timeout_s", None)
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

    # an actor's start (imports, _init_worker): its own limit, else the episode's
    startup_s = getattr(cfg, "startup_timeout_s", None) or limit
    startup_streak = [0]  # actors in a row that did not start within it

    def new_actors(k: int) -> list:
        """``k`` new actors, once they are up (their imports and ``_init_worker`` done), so that an
        episode's clock (``cfg.episode_timeout_s``) starts with the episode, not with the process.

        An actor not up within the limit hangs at start-up: it is killed and another started in its place;
        after ``max_startup_failures`` such actors in a row the run stops (:class:`WorkersCannotStart`)."""
        actors: list = []
        while len(actors) < k:
            fresh = [remote.remote(cfg, cfg.torch_threads, job_fn) for _ in range(k - len(actors))]
            stats["actors"] += len(fresh)
            refs = [a.pid.remote() for a in fresh]
            ready, _ = ray.wait(refs, num_returns=len(refs), timeout=startup_s)
            for actor, ref in zip(fresh, refs):
                if ref in ready or startup_s is None:
                    try:
                        ray.get(ref)
                    except RayActorError:  # it died at start: its first job will say so (and be retried)
                        pass
                    actors.append(actor)
                    startup_streak[0] = 0
                    continue
                stats["startup_timeouts"] += 1
                startup_streak[0] += 1
                logger.warning("a Ray actor did not start within the %g s limit (--startup-timeout-s, default "
                               "--episode-timeout-s): its imports or initializer hang; killed, starting another",
                               startup_s)
                ray.kill(actor, no_restart=True)
            if startup_streak[0] >= max_startup_failures:
                for actor in actors:
                    ray.kill(actor, no_restart=True)
                raise WorkersCannotStart(
                    f"{startup_streak[0]} Ray actors in a row did not start within the {startup_s:g} s limit "
                    "(--startup-timeout-s, default --episode-timeout-s): their imports or initializer hang; the "
                    "records so far are kept, rerun with --resume once actors start")
        return actors

    def new_actor():
        return new_actors(1)[0]

    pending = list(reversed(jobs))  # pop() from the end keeps submission order
    attempts: dict[Job, int] = {}
    running: dict[Any, tuple[Any, Job]] = {}  # object ref -> (actor, job)
    since: dict[Any, float] = {}  # object ref -> time.monotonic() at submission
    idle: list = []

    preparing: dict[Any, Any] = {}  # prepare() ref -> the run() ref it precedes on the same actor

    def submit(actor, job: Job) -> None:
        attempts[job] = attempts.get(job, 0) + 1
        prep = actor.prepare.remote(job)  # the env build: the episode's clock starts when it is done
        ref = actor.run.remote(job)
        running[ref] = (actor, job)
        preparing[prep] = ref
        since[ref] = time.monotonic()  # the build's limit; the episode's starts when prepare() is done
        if on_submit is not None:
            on_submit(actor, job, attempts[job])

    def overdue() -> Any:
        """A running ref past ``limit`` (its actor killed and replaced, its error record made), or None."""
        now = time.monotonic()
        ref = next((r for r in running if now - since[r] > limit), None) if limit is not None else None
        if ref is None:
            return None
        actor, job = running.pop(ref)
        since.pop(ref)
        task, arm_idx, episode_id, _ = job
        logger.warning("episode %s/%s/%d ran past %g s; killing its actor", task, cfg.arms[arm_idx].name,
                       episode_id, limit)
        ray.kill(actor, no_restart=True)
        idle.append(new_actor())
        stats["timeouts"] += 1
        return make_record(arm=cfg.arms[arm_idx].name, task=task, episode_id=episode_id, seed=cfg.seed + episode_id,
                           error=f"episode ran past the {limit:g} s limit (--episode-timeout-s); its Ray actor "
                                 "was killed")

    try:
        idle.extend(new_actors(n))
        while pending or running:
            while pending and idle:
                submit(idle.pop(), pending.pop())
            clocks = [limit - (time.monotonic() - since[r]) for r in running] if limit is not None else []
            wait_s = None if limit is None or not clocks else max(0.0, min(clocks)) + 0.01
            done, _ = ray.wait(list(preparing) + list(running), num_returns=1, timeout=wait_s)
            if not done:
                rec = overdue()
                if rec is not None:
                    record(rec)
                    stats["episodes"] += 1
                continue
            ref = done[0]
            if ref in preparing:  # built (or its actor died: run() says so)
                run_ref = preparing.pop(ref)
                if run_ref in running:
                    since[run_ref] = time.monotonic()
                continue
            actor, job = running.pop(ref)
            since.pop(ref, None)
            try:
                rec = ray.get(ref)
            except RayTaskError as e:  # the job function raised (a full disk): stop the run
                cause = getattr(e, "cause", None)
                raise (cause if isinstance(cause, Exception) else RuntimeError(str(e).splitlines()[0])) from None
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
                                   error=f"Ray actor lost {_times(attempts[job])} (max_retries={max_retries}): "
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
