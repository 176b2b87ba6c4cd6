"""``eve-eval``: paired steered-vs-unsteered evaluation; ``eve-eval merge``: join shards.

Examples::

    eve-eval --preset demo
    eve-eval --preset table1 --episodes 100 --out outputs/table1
    eve-eval --tasks PickCube-v1@qpos0.2 --arms base ensemble resample --episodes 75 --workers 2
    eve-eval --preset table1 --verifier.backend vlm --verifier.vlm-base-url http://127.0.0.1:8000/v1
    eve-eval --preset table1 --shard-id 0 --num-shards 2 --out outputs/s0   # on two machines, then:
    eve-eval merge outputs/s0 outputs/s1 --out outputs/merged
    eve-eval report outputs/merged   # (re)write report.html of a folder, finished or still running
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import datetime as dt
import logging
import multiprocessing as mp
import sys
from dataclasses import dataclass
from pathlib import Path

__all__ = ["EvalArgs", "main", "run_eval"]

logger = logging.getLogger(__name__)


@dataclass
class EvalArgs:
    """Command line of eve-eval: a preset plus overrides (None keeps the preset's value)."""

    preset: str = "demo"
    """Named preset from eve_gym.eval.presets (demo, table1, steering, incorporators, guidance, paths,
    weights, triggers, oracle_error, cost, smoke)."""
    tasks: tuple[str, ...] | None = None
    arms: tuple[str, ...] | None = None
    """Arm names from eve_gym.eval.presets.ARMS (base, pivot, primitive, ensemble, resample, override,
    average, select, always, fixed_rate, progress, stac_or_progress, cumulative)."""
    episodes: int | None = None
    seed: int | None = None
    out: str | None = None
    resume: bool = False
    workers: int | None = None
    shard_id: int = 0
    num_shards: int = 1
    verifiers: str | None = None
    """Verifier backend: "oracle" (privileged state, offline) or "vlm" (OpenAI-compatible server)."""
    vlm_base_url: tuple[str, ...] | None = None
    vlm_model: str | None = None
    policy: str | None = None
    stac_threshold: float | None = None
    num_candidates: int | None = None
    videos: int | None = None
    guidance_scale: float | None = None
    guidance_steps: int | None = None


def resolve(args: EvalArgs):
    from eve_gym.eval.presets import ARMS, get_preset

    cfg = get_preset(args.preset)
    over = {k: getattr(args, k) for k in ("tasks", "episodes", "seed", "out", "workers", "policy",
                                          "stac_threshold", "num_candidates", "videos") if getattr(args, k) is not None}
    if args.arms is not None:
        unknown = [a for a in args.arms if a not in ARMS]
        if unknown:
            raise SystemExit(f"eve-eval: unknown arms {unknown}; known: {sorted(ARMS)}")
        over["arms"] = tuple(ARMS[a] for a in args.arms)
    arms = over.get("arms", cfg.arms)
    if args.guidance_scale is not None or args.guidance_steps is not None:
        arms = tuple(dataclasses.replace(a, **{k: getattr(args, k) for k in ("guidance_scale", "guidance_steps")
                                               if getattr(args, k) is not None}) if a.verifiers else a for a in arms)
        over["arms"] = arms
    ver = {}
    if args.verifiers is not None:
        ver["backend"] = args.verifiers
    if args.vlm_base_url is not None:
        ver["vlm_base_url"] = args.vlm_base_url
    if args.vlm_model is not None:
        ver["vlm_model"] = args.vlm_model
    if ver:
        over["verifier"] = dataclasses.replace(cfg.verifier, **ver)
    over.update(resume=args.resume, shard_id=args.shard_id, num_shards=args.num_shards)
    cfg = dataclasses.replace(cfg, **over)
    if cfg.out is None:
        now = dt.datetime.now()
        cfg = dataclasses.replace(cfg, out=f"outputs/eval/{now:%Y-%m-%d}/{now:%H%M%S}_{args.preset}")
    return cfg


# ---------------------------------------------------------------------- workers
_RUNTIMES: dict = {}
_CFG = None


def _init_worker(cfg, threads: int) -> None:
    import torch

    global _CFG
    torch.set_num_threads(threads)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    _CFG = cfg


def _job(job):
    from eve_gym.eval.runner import ArmRuntime, run_episode

    task, arm_idx, episode_id, video = job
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
        except Exception as e:  # noqa: BLE001 - a broken env build is recorded, not raised
            from eve_gym.eval.records import make_record
            _RUNTIMES.pop(key, None)
            return make_record(arm=_CFG.arms[arm_idx].name, task=task, episode_id=episode_id,
                               seed=_CFG.seed + episode_id, error=f"building the arm failed: {type(e).__name__}: {e}")
    return run_episode(rt, episode_id, video_path=video)


def run_eval(cfg, *, argv: list[str] | None = None, progress: bool = True) -> dict:
    """Runs (or resumes) ``cfg``; writes manifest first, one record per finished episode, the report."""
    from tqdm import tqdm

    from eve_gym.eval.records import RunDirectory, build_manifest, shard_episodes
    from eve_gym.eval.report import format_table, write_report

    run = RunDirectory(cfg.out)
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
    wins = collections.defaultdict(lambda: [0, 0])
    bar = tqdm(total=len(jobs), desc="eve-eval", disable=not progress)

    def record(rec):
        run.append(rec)
        w = wins[rec["arm"]]
        w[0] += int(rec["success_once"])
        w[1] += 1
        bar.update(1)
        bar.set_postfix({k: f"{v[0]}/{v[1]}" for k, v in wins.items()})

    if cfg.workers > 1 and len(jobs) > 1:
        ctx = mp.get_context("spawn")
        with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=(cfg, cfg.torch_threads)) as pool:
            for rec in pool.imap_unordered(_job, jobs):
                record(rec)
    else:
        _init_worker(cfg, cfg.torch_threads)
        for job in jobs:
            record(_job(job))
        for rt in _RUNTIMES.values():
            rt.close()
        _RUNTIMES.clear()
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
    return summary


def _merge(argv: list[str]) -> None:
    from eve_gym.eval.records import merge_runs
    from eve_gym.eval.report import format_table, write_report

    p = argparse.ArgumentParser(prog="eve-eval merge", description="join shard outputs, de-duplicated")
    p.add_argument("inputs", nargs="+")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    stats = merge_runs(a.inputs, a.out)
    print(f"merged {stats}")
    print(format_table(write_report(a.out)))
    from eve_gym.eval.html_report import try_write_html_report

    page = try_write_html_report(a.out)
    if page is not None:
        print(f"report: {page.resolve()}")


def main(argv: list[str] | None = None) -> None:
    import tyro

    argv = sys.argv[1:] if argv is None else argv
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if argv and argv[0] == "merge":
        _merge(argv[1:])
        return
    if argv and argv[0] == "report":
        from eve_gym.eval.html_report import main as report_main

        report_main(argv[1:])
        return
    args = tyro.cli(EvalArgs, args=argv, description=__doc__)
    run_eval(resolve(args), argv=["eve-eval", *argv])


if __name__ == "__main__":
    main()
