"""Run an evaluation: the jobs of a config (resumable, sharded), on this process, worker processes or Ray.

:func:`run_eval` writes the manifest first, one record per finished episode (``episodes.jsonl``), then
the report; ``eve-eval`` (:mod:`eve_gym.cli.eval`) is its command line. Episodes run in
:mod:`eve_gym.eval.worker`.
"""
from __future__ import annotations

import collections
import dataclasses
import datetime as dt
import logging
import sys
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm

from eve_gym.eval.pool import EpisodePool, WorkersCannotStart
from eve_gym.eval.ray_executor import run_on_ray
from eve_gym.eval.runner import resolve_guidance_scales
from eve_gym.eval.worker import PRELOAD, _init_worker, _job, close_runtimes, group_jobs
from eve_gym.numerics import numerics_report
from eve_gym.reporting.html_report import try_write_html_report
from eve_gym.reporting.report import format_table, write_report
from eve_gym.runs import DiskFull, RunDirectory, RunLock, build_manifest, is_disk_full, make_record, shard_episodes

__all__ = ["RunAborted", "run_eval"]

logger = logging.getLogger(__name__)


class RunAborted(RuntimeError):
    """The run stopped early (too many failed episodes in a row); what was recorded is kept."""


def run_eval(cfg, *, argv: list[str] | None = None, progress: bool = True, executor: str = "local",
             ray_address: str | None = None, ray_max_retries: int = 2, episode_fn: Callable | None = None) -> dict:
    """Runs (or resumes) ``cfg``; writes manifest first, one record per finished episode, the report.

    ``executor="ray"`` runs the episodes on Ray actors (:mod:`eve_gym.eval.ray_executor`) at
    ``ray_address`` (None: a local Ray instance), an episode whose actor was lost re-run at most
    ``ray_max_retries`` times; this process still writes every record. With
    ``cfg.workers > 1`` or a limit (``cfg.episode_timeout_s``, ``cfg.startup_timeout_s``) set, episodes run in an
    :class:`~eve_gym.eval.pool.EpisodePool`: a worker that dies in an episode (a native crash, a
    kill) or overruns the limit costs that episode (an error record), not the run.

    The run folder is locked (:class:`~eve_gym.runs.RunLock`) while it is written.
    ``episode_fn`` replaces the worker's job function (``eve_gym.eval.worker._job``; importable by
    name, it is sent to the workers): tests inject crashes and hangs with it.

    Raises:
        RunAborted: after ``cfg.max_consecutive_errors`` failed episodes in a row (the records so far
            and their report are written first, so ``--resume`` continues).
        RunLocked: another live process writes ``cfg.out``; nothing was written.
        DiskFull: the filesystem of ``cfg.out`` filled up; the records written are whole, and
            ``--resume`` after freeing space runs the rest.
    """
    if executor not in ("local", "ray"):
        raise ValueError(f"`executor` must be 'local' or 'ray', got {executor!r}")
    if ray_max_retries < 0:
        raise ValueError(f"`ray_max_retries` must be >= 0, got {ray_max_retries}")

    run = RunDirectory(cfg.out)
    with RunLock(cfg.out):
        return _run_locked(cfg, run, argv=argv, progress=progress, executor=executor, ray_address=ray_address,
                           ray_max_retries=ray_max_retries, episode_fn=episode_fn or _job)


def _lost_record(cfg, job, reason: str) -> dict | list[dict]:
    """The error record of a job whose worker died or overran ``--episode-timeout-s`` (one per episode of a
    group job, ``--num-envs`` > 1)."""

    task, arm_idx, episodes, _ = job
    ids = episodes if isinstance(episodes, tuple) else (episodes,)
    recs = [make_record(arm=cfg.arms[arm_idx].name, task=task, episode_id=i, seed=cfg.seed + i, error=reason)
            for i in ids]
    return recs if isinstance(episodes, tuple) else recs[0]


def _run_locked(cfg, run, *, argv, progress: bool, executor: str, ray_address, ray_max_retries: int,
                episode_fn: Callable) -> dict:
    if cfg.resume:
        run.repair()
    episodes = shard_episodes(cfg.episodes, cfg.shard_id, cfg.num_shards)

    guidance = resolve_guidance_scales(cfg)  # the scale each steered arm runs at, per task (issue 37)
    if not (cfg.resume and Path(cfg.out, "manifest.json").is_file()):
        run.write_manifest(build_manifest(dataclasses.asdict(cfg), argv=argv or sys.argv,
                                          seeds=[cfg.seed + i for i in episodes], extra={"guidance_scale": guidance}))
    else:  # a resumed (or extended) run: keep the original manifest and log this invocation beside it
        manifest = run.read_manifest()
        manifest.setdefault("resumed", []).append(
            {"argv": list(argv or sys.argv), "time": dt.datetime.now(dt.timezone.utc).isoformat(),
             "arms": [a.name for a in cfg.arms], "episodes": cfg.episodes, "tasks": list(cfg.tasks),
             "config": dataclasses.asdict(cfg), "numerics": numerics_report(), "guidance_scale": guidance})
        run.write_manifest(manifest)
    done = run.done_keys() if cfg.resume else set()
    jobs = []
    for task in cfg.tasks:
        for i in episodes:
            for a, arm in enumerate(cfg.arms):
                if (arm.name, task, i) in done:
                    continue
                video = (str(Path(cfg.out) / "videos" / f"{task.replace('@', '_')}__{arm.name}__ep{i}.mp4")
                         if i < cfg.videos else None)
                jobs.append((task, a, i, video))
    logger.info("%d episodes to run (%d already recorded)", len(jobs), len(done))
    n_jobs = len(jobs)
    if getattr(cfg, "num_envs", 1) > 1:  # B envs in one stack: a job is a group of one (task, arm)'s episodes
        jobs = group_jobs(jobs, 4 * cfg.num_envs)
    wins = collections.defaultdict(lambda: [0, 0])
    bar = tqdm(total=n_jobs, desc="eve-eval", disable=not progress)
    streak = [0, ""]

    def record(rec):
        if isinstance(rec, list):  # a group's records (--num-envs > 1)
            for r in rec:
                record(r)
            return
        run.append(rec)
        w = wins[rec["arm"]]
        w[0] += int(rec["success_once"] and not rec["error"])
        w[1] += int(not rec["error"])
        bar.update(1)
        bar.set_postfix({k: f"{v[0]}/{v[1]}" for k, v in wins.items()})
        streak[:] = [streak[0] + 1, rec["error"]] if rec["error"] else [0, ""]
        if streak[0] >= cfg.max_consecutive_errors:
            first = str(streak[1]).splitlines()[0]
            raise RunAborted(f"stopped after {streak[0]} failed episodes in a row (last: {rec['task']}/{rec['arm']}"
                             f"/{rec['episode_id']}: {first}); fix the cause, then rerun with --resume")

    aborted = None
    try:
        if executor == "ray":
            run_on_ray(cfg, jobs, record, address=ray_address, max_retries=ray_max_retries, job_fn=episode_fn)
        elif jobs and ((cfg.workers > 1 and len(jobs) > 1) or cfg.episode_timeout_s is not None
                       or cfg.startup_timeout_s is not None):
            with EpisodePool(min(cfg.workers, len(jobs)), target=episode_fn,
                             on_lost=lambda job, why: _lost_record(cfg, job, why), initializer=_init_worker,
                             initargs=(cfg, cfg.torch_threads), finalizer=close_runtimes,
                             timeout_s=cfg.episode_timeout_s, startup_timeout_s=cfg.startup_timeout_s,
                             preload=PRELOAD) as pool:
                for rec in pool.run(jobs):
                    record(rec)
        else:
            _init_worker(cfg, cfg.torch_threads)
            for job in jobs:
                # a group (--num-envs > 1) streams its records as its episodes end
                record(episode_fn(job, emit=record) if episode_fn is _job else episode_fn(job))
    except (RunAborted, DiskFull) as e:
        aborted = e
    except WorkersCannotStart as e:  # the pool's workers hang at start-up: the run stops in one line
        aborted = RunAborted(str(e))
    finally:
        close_runtimes()
        bar.close()
    if isinstance(aborted, DiskFull):
        try:  # the report too needs space; the records are what must stay whole
            write_report(cfg.out)
        except (DiskFull, OSError) as e:
            logger.warning("could not write the report on the full disk: %s", e)
        raise aborted
    try:
        summary = write_report(cfg.out)
    except OSError as e:
        if is_disk_full(e):  # the records are all written; --resume rewrites the report once there is space
            raise DiskFull(f"no space left on the device of {cfg.out} writing the report ({e.strerror}); the "
                           "records are whole: free space, then rerun with --resume") from None
        raise

    page = try_write_html_report(cfg.out)
    if progress:
        print(format_table(summary))
        print(f"\noutputs: {Path(cfg.out).resolve()} (manifest.json, episodes.jsonl, summary.json, "
              "summary.txt, sankey/, videos/, verifier_calls/)")
        if page is not None:
            print(f"report: {page.resolve()}")
    if aborted is not None:
        raise aborted
    return summary
