"""``eve-eval``: paired steered-vs-unsteered evaluation; ``eve-eval merge``: join shards.

Examples::

    eve-eval --preset demo
    eve-eval --preset table1 --episodes 100 --out outputs/table1
    eve-eval --tasks PickCube-v1@qpos0.2 --arms base ensemble resample --episodes 75 --workers 2
    eve-eval --preset table1 --verifiers vlm --vlm-base-url http://127.0.0.1:8000/v1 --image-size 504 --sensor-size 512
    eve-eval --preset table1 --shard-id 0 --num-shards 2 --out outputs/s0   # on two machines, then:
    eve-eval merge outputs/s0 outputs/s1 --out outputs/merged
    eve-eval report outputs/merged   # (re)write report.html of a folder, finished or still running

Bad input (unknown task, shift or arm, counts < 1, a policy that does not load, a calibration made
for another K or policy, an unreachable VLM server, an --out that already holds results) stops
with one line and exit status 2 before any env is built. The VLM API key is read from the
environment variable EVE_VLM_API_KEY only. Exit status 1: every episode of some arm errored, or
the run stopped after --max-consecutive-errors failed episodes in a row.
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
from typing import Literal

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
    """Continue the run in --out: skip the episodes already recorded (a half-written last line is repaired)."""
    overwrite: bool = False
    """Replace the results already in --out (without it or --resume such a folder is refused)."""
    workers: int | None = None
    shard_id: int = 0
    num_shards: int = 1
    verifiers: str | None = None
    """Verifier backend: "oracle" (privileged state, offline), "vlm" (OpenAI-compatible server) or
    "pixel" (the image-only verifier, started on loopback, asked through the VLM path)."""
    vlm_base_url: tuple[str, ...] | None = None
    vlm_model: str | None = None
    vlm_timeout_s: float | None = None
    image_size: int | None = None
    """Long side of the images sent to the VLM (a multiple of 28; default 448)."""
    sensor_size: int | None = None
    """Render resolution of the verifier camera (default 256)."""
    policy: str | None = None
    sampling: tuple[str, ...] | None = None
    """Stochastic sampling of the candidates, KEY=VALUE: temperature=1.5, mix=0.5 mix_steps=3 (flow only);
    candidate 0, the executed nominal, stays the shipped sampler's. Default: off."""
    stac_threshold: float | None = None
    num_candidates: int | None = None
    videos: int | None = None
    guidance_scale: float | None = None
    guidance_steps: int | None = None
    executor: Literal["local", "ray"] = "local"
    """Where episodes run: "local" (this process, or --workers processes) or "ray" (Ray actors)."""
    ray_address: str | None = None
    """With --executor ray: a running cluster (HOST:PORT or "auto"); None starts a local one."""
    max_consecutive_errors: int | None = None
    """Stop after this many failed episodes in a row (default 10)."""


_COUNTS = {"episodes": 1, "workers": 1, "num_candidates": 2, "videos": 0, "seed": 0, "num_shards": 1,
           "shard_id": 0, "image_size": 28, "sensor_size": 16, "guidance_steps": 1, "max_consecutive_errors": 1}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def resolve(args: EvalArgs):
    """The preset with the flags applied; raises ConfigError (one line, naming the flag) on bad input."""
    from eve_gym.eval.preflight import ConfigError
    from eve_gym.eval.presets import PRESETS

    for name, low in _COUNTS.items():
        value = getattr(args, name)
        if value is not None and value < low:
            raise ConfigError(f"{_flag(name)} must be >= {low}, got {value}")
    if args.preset not in PRESETS:
        raise ConfigError(f"--preset: unknown preset {args.preset!r}; known: {sorted(PRESETS)}")
    if args.num_shards is not None and args.shard_id >= args.num_shards:
        raise ConfigError(f"--shard-id must be < --num-shards {args.num_shards}, got {args.shard_id}")
    if args.tasks is not None and not args.tasks:
        raise ConfigError("--tasks must name at least one task")
    if args.arms is not None and not args.arms:
        raise ConfigError("--arms must name at least one arm")
    try:
        return _resolve(args)
    except (ValueError, KeyError) as e:
        raise ConfigError(str(e.args[0]) if e.args else str(e)) from None


def _resolve(args: EvalArgs):
    from eve_gym.eval.preflight import ConfigError
    from eve_gym.eval.presets import ARMS, get_preset

    cfg = get_preset(args.preset)
    if args.sampling is not None:
        from eve_gym.policies.modeling import parse_sampling

        try:
            parse_sampling(args.sampling)
        except ValueError as e:
            raise ConfigError(f"--sampling: {e}") from None
    over = {k: getattr(args, k) for k in ("tasks", "episodes", "seed", "out", "workers", "policy", "sampling",
                                          "stac_threshold", "num_candidates", "videos", "max_consecutive_errors")
            if getattr(args, k) is not None}
    if args.arms is not None:
        unknown = [a for a in args.arms if a not in ARMS]
        if unknown:
            raise ConfigError(f"--arms: unknown arm {unknown[0]!r}; known: {sorted(ARMS)}")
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
    for k in ("vlm_timeout_s", "image_size", "sensor_size"):
        if getattr(args, k) is not None:
            ver[k] = getattr(args, k)
    if ver:
        over["verifier"] = dataclasses.replace(cfg.verifier, **ver)
    over.update(resume=args.resume, overwrite=args.overwrite, shard_id=args.shard_id, num_shards=args.num_shards)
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


def _wrapper(env, name: str):
    while env is not None:
        if type(env).__name__ == name:
            return env
        env = getattr(env, "env", None)
    return None


def _instrument(rt) -> None:
    """Hooks fault counters into a built runtime (the verifier ensemble's audit slot)."""
    ens = _wrapper(rt.env, "VerifierEnsemble")
    if ens is not None and not isinstance(ens.audit, _FaultCounter):
        ens.audit = _FaultCounter(ens.audit)


def _episode_faults(rt) -> dict[str, int]:
    """This episode's counted faults (verifier abstentions by kind, non-finite policy chunks); resets them."""
    faults: dict[str, int] = {}
    ens = _wrapper(rt.env, "VerifierEnsemble")
    if ens is not None and isinstance(ens.audit, _FaultCounter):
        faults.update(ens.audit.counts)
        ens.audit.counts.clear()
    for wrapper, attr in (("CandidateSampling", "num_nonfinite_candidates"),
                          ("GuidedIncorporation", "num_nonfinite_guided")):
        w = _wrapper(rt.env, wrapper)
        n = int(getattr(w, attr).sum()) if w is not None and hasattr(w, attr) else 0
        if n:
            faults[attr[4:]] = n
    return {k: int(v) for k, v in sorted(faults.items())}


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
            _instrument(rt)
        except Exception as e:  # noqa: BLE001 - a broken env build is recorded, not raised
            from eve_gym.eval.records import make_record
            _RUNTIMES.pop(key, None)
            logger.error("building %s/%s failed: %s: %s", task, _CFG.arms[arm_idx].name, type(e).__name__, e)
            return make_record(arm=_CFG.arms[arm_idx].name, task=task, episode_id=episode_id,
                               seed=_CFG.seed + episode_id, error=f"building the arm failed: {type(e).__name__}: {e}")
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
    wins = collections.defaultdict(lambda: [0, 0])
    bar = tqdm(total=len(jobs), desc="eve-eval", disable=not progress)
    streak = [0, ""]

    def record(rec):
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
                record(_job(job))
    except RunAborted as e:
        aborted = e
    finally:
        for rt in _RUNTIMES.values():
            try:
                rt.close()
            except Exception:  # noqa: BLE001
                logger.exception("closing a runtime failed")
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
    if aborted is not None:
        raise aborted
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


def _fail(msg: str, code: int) -> None:
    print(f"eve-eval: error: {msg}", file=sys.stderr)
    raise SystemExit(code)


def main(argv: list[str] | None = None) -> None:
    import tyro

    from eve_gym.eval.preflight import ConfigError, preflight, summary_errors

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
    try:
        cfg = resolve(args)
        preflight(cfg)
    except ConfigError as e:
        _fail(str(e), 2)
    try:
        summary = run_eval(cfg, argv=["eve-eval", *argv], executor=args.executor, ray_address=args.ray_address)
    except RunAborted as e:
        _fail(str(e), 1)
    bad = summary_errors(summary)
    if bad:
        _fail("; ".join(bad) + " (see error in episodes.jsonl)", 1)


if __name__ == "__main__":
    main()
