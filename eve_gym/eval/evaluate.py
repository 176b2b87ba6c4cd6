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
import multiprocessing as mp
import sys
from pathlib import Path

from eve_gym.eval.worker import _init_worker, _job, close_runtimes, group_jobs

__all__ = ["RunAborted", "run_eval"]

logger = logging.getLogger(__name__)


class RunAborted(RuntimeError):
    """The run stopped early (too many failed episodes in a row); what was recorded is kept."""


def run_eval(cfg, *, argv: list[str] | None = None, progress: bool = True, executor: str = "local",
             ray_address: str | None = None) -> dict:
    """Runs (or resumes) ``cfg``; writes manifest first, one record per finished episode, the report.

    ``executor="ray"`` runs the episodes on Ray actors (:mod:`eve_gym.eval.ray_executor`) at
    ``ray_address`` (None: a local Ray instance); this process still writes every record.

    Raises:
        RunAborted: after ``cfg.max_consecutive_errors`` failed episodes in a row (the records so far
            and their report are written first, so ``--resume`` continues).
    """
    if executor not in ("local", "ray"):
        raise ValueError(f"`executor` must be 'local' or 'ray', got {executor!r}")
    from tqdm import tqdm

    from eve_gym.eval.records import RunDirectory, build_manifest, shard_episodes
    from eve_gym.eval.report import format_table, write_report

    run = RunDirectory(cfg.out)
    if cfg.resume:
        run.repair()
    episodes = shard_episodes(cfg.episodes, cfg.shard_id, cfg.num_shards)
    if not (cfg.resume and Path(cfg.out, "manifest.json").is_file()):
        run.write_manifest(build_manifest(dataclasses.asdict(cfg), argv=argv or sys.argv,
                                          seeds=[cfg.seed + i for i in episodes]))
    else:  # a resumed (or extended) run: keep the original manifest and log this invocation beside it
        manifest = run.read_manifest()
        manifest.setdefault("resumed", []).append(
            {"argv": list(argv or sys.argv), "time": dt.datetime.now(dt.timezone.utc).isoformat(),
             "arms": [a.name for a in cfg.arms], "episodes": cfg.episodes, "tasks": list(cfg.tasks),
             "config": dataclasses.asdict(cfg)})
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
            from eve_gym.eval.ray_executor import run_on_ray

            run_on_ray(cfg, jobs, record, address=ray_address)
        elif cfg.workers > 1 and len(jobs) > 1:
            ctx = mp.get_context("spawn")
            with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=(cfg, cfg.torch_threads)) as pool:
                for rec in pool.imap_unordered(_job, jobs):
                    record(rec)
        else:
            _init_worker(cfg, cfg.torch_threads)
            for job in jobs:
                record(_job(job, emit=record))  # a group streams its records as its episodes end
    except RunAborted as e:
        aborted = e
    finally:
        close_runtimes()
        bar.close()
    summary = write_report(cfg.out)
    from eve_gym.eval.html_report import try_write_html_report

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
