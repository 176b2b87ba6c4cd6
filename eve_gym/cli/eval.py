"""``eve-eval``: paired steered-vs-unsteered evaluation; ``eve-eval merge``: join shards.

Examples::

    eve-eval --preset demo
    eve-eval --preset table1 --episodes 100 --out outputs/table1
    eve-eval --tasks PickCube-v1@qpos0.2 --arms base ensemble resample --episodes 75 --workers 2
    eve-eval --tasks PickCube-v1@qpos0.2 --arms base ensemble --episodes 40 --num-envs 4   # 4 envs, one stack
    eve-eval --preset table1 --sim-backend gpu --num-envs 64 --device cuda                 # on a CUDA machine
    eve-eval --preset table1 --verifiers vlm --vlm-base-url http://127.0.0.1:8000/v1 --image-size 504 --sensor-size 512
    eve-eval --preset table1 --shard-id 0 --num-shards 2 --out outputs/s0   # on two machines, then:
    eve-eval merge outputs/s0 outputs/s1 --out outputs/merged   # --compress: episodes.jsonl.gz, to commit
    eve-eval report outputs/merged   # (re)write report.html of a folder, finished or still running
    eve-eval legibility-run --task PickCube-v1@qpos0.1 --out outputs/legibility   # prompt-image legibility

Bad input (unknown task, shift or arm, counts < 1, a policy that does not load, a calibration made
for another K or policy, an unreachable VLM server, an --out that already holds results,
--sim-backend gpu or --device cuda without CUDA, --num-envs > 1 with a task or arm that cannot batch) stops
with one line and exit status 2 before any env is built. The VLM API key is read from the
environment variable EVE_VLM_API_KEY only. One process writes a folder at a time: an --out (or
merge --out) that another live process writes is refused with its pid, exit 2; a killed run's lock
is taken over. Exit status 1: every episode of some arm errored, the run stopped after
--max-consecutive-errors failed episodes in a row, or the disk filled up (what was written stays
whole; --resume after freeing space completes the run).
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from eve_gym.eval.preflight import ConfigError, preflight, summary_errors
from eve_gym.eval.presets import ARMS, PRESETS, get_preset
from eve_gym.policies.modeling import parse_sampling
from eve_gym.runs import DiskFull, RunLock, RunLocked, merge_runs

__all__ = ["EvalArgs", "main", "resolve"]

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
    """Guidance scale of every steered arm; default: each arm's own, else the policy's (its card's
    ``guidance_scale``: 2 for the diffusion policies, 7.5 for the flow policies), recorded in manifest.json."""
    guidance_steps: int | None = None
    executor: Literal["local", "ray"] = "local"
    """Where episodes run: "local" (this process, or --workers processes) or "ray" (Ray actors)."""
    ray_address: str | None = None
    """With --executor ray: a running cluster (HOST:PORT or "auto"); None starts a local one."""
    ray_max_retries: int = 2
    """With --executor ray: re-runs of an episode whose actor was lost (its process or node died), then an error
    record; 0 records the first loss (a crash that repeats costs one actor start-up, not three)."""
    max_consecutive_errors: int | None = None
    """Stop after this many failed episodes in a row (default 10)."""
    max_episode_steps: int | None = None
    """Episode horizon in env steps (default: the task's own, ``TaskAdapter.horizon``)."""
    episode_timeout_s: float | None = None
    """Wall-clock limit of one episode in seconds: a worker still in it is killed and replaced, and the episode
    is recorded as an error (episodes then run in worker processes, even with --workers 1). A worker's start-up
    (imports, initializer) gets the same limit (unless --startup-timeout-s): one that hangs there is replaced
    and its episode run by the next; three in a row stop the run. Default: none."""
    startup_timeout_s: float | None = None
    """Wall-clock limit of a worker's (or Ray actor's) start-up in seconds, apart from --episode-timeout-s
    (episodes then run in worker processes, even with --workers 1). Default: the episode limit."""
    accept_modified_weights: bool = False
    """Load a checkpoint whose weights do not match the SHA-256 in its card.json (local experiments only)."""
    num_envs: int | None = None
    """Envs per worker stepped as one batch (B, default 1): B episodes at a time, the records of single-env runs."""
    sim_backend: Literal["cpu", "gpu"] | None = None
    """ManiSkill backend: "cpu" (default; B > 1 as B CPU envs) or "gpu" (its batched GPU env; needs CUDA)."""
    device: Literal["cpu", "cuda", "auto"] | None = None
    """Device of the policy, candidates, STAC, aggregation and guidance (default cpu; auto = cuda if present)."""


_COUNTS = {"episodes": 1, "workers": 1, "num_candidates": 2, "videos": 0, "seed": 0, "num_shards": 1,
           "shard_id": 0, "image_size": 28, "sensor_size": 16, "guidance_steps": 1, "max_consecutive_errors": 1,
           "max_episode_steps": 1, "num_envs": 1, "ray_max_retries": 0}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def resolve(args: EvalArgs):
    """The preset with the flags applied; raises ConfigError (one line, naming the flag) on bad input."""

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
    cfg = get_preset(args.preset)
    if args.sampling is not None:
        try:
            parse_sampling(args.sampling)
        except ValueError as e:
            raise ConfigError(f"--sampling: {e}") from None
    over = {k: getattr(args, k) for k in ("tasks", "episodes", "seed", "out", "workers", "policy", "sampling",
                                          "stac_threshold", "num_candidates", "videos", "max_consecutive_errors",
                                          "max_episode_steps", "episode_timeout_s", "startup_timeout_s", "num_envs",
                                          "sim_backend", "device")
            if getattr(args, k) is not None}
    if args.accept_modified_weights:
        over["accept_modified_weights"] = True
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


def _merge(argv: list[str]) -> None:
    from eve_gym.reporting.report import format_table, write_report  # noqa: PLC0415  keeps scipy off eve-eval --help

    p = argparse.ArgumentParser(prog="eve-eval merge", description="join shard outputs, de-duplicated")
    p.add_argument("inputs", nargs="+")
    p.add_argument("--out", required=True)
    p.add_argument("--compress", action="store_true",
                   help="write episodes.jsonl.gz (gzip, reproducible bytes) instead of episodes.jsonl (to commit)")
    a = p.parse_args(argv)

    try:
        stats = merge_runs(a.inputs, a.out, compress=a.compress)
    except RunLocked as e:
        _fail(f"--out: {e}", 2)
    print(f"merged {stats}")
    print(format_table(write_report(a.out)))
    from eve_gym.reporting.html_report import try_write_html_report  # noqa: PLC0415  keeps scipy off eve-eval --help

    page = try_write_html_report(a.out)
    if page is not None:
        print(f"report: {page.resolve()}")


def _fail(msg: str, code: int) -> None:
    print(f"eve-eval: error: {msg}", file=sys.stderr)
    raise SystemExit(code)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if argv and argv[0] == "merge":
        _merge(argv[1:])
        return
    if argv and argv[0] == "legibility-run":  # eve_gym/eval/legibility_run.py: the oracle arm with probes
        from eve_gym.eval.legibility_run import main as legibility_main  # noqa: PLC0415  cli defers the implementation (the simulator) until after parsing

        legibility_main(argv[1:])
        return
    if argv and argv[0] == "report":
        from eve_gym.cli.report import main as report_main  # noqa: PLC0415  keeps scipy off eve-eval --help; `eve-eval report` is `eve-report html`

        if report_main(["html", *argv[1:]]):
            raise SystemExit(1)
        return
    args = tyro.cli(EvalArgs, args=argv, description=__doc__)

    lock = None
    try:  # the lock is released however this ends (a refused config too: a caller may run main again)
        try:
            cfg = resolve(args)
            if cfg.out is not None and Path(cfg.out).is_dir():  # held before preflight's checks and --overwrite
                lock = RunLock(cfg.out).acquire()
            preflight(cfg)
        except ConfigError as e:
            _fail(str(e), 2)
        except RunLocked as e:
            _fail(f"--out: {e}", 2)
        from eve_gym.eval.evaluate import RunAborted, run_eval  # noqa: PLC0415  cli defers the implementation (the simulator) until the config is checked

        try:
            summary = run_eval(cfg, argv=["eve-eval", *argv], executor=args.executor, ray_address=args.ray_address,
                               ray_max_retries=args.ray_max_retries)
        except RunLocked as e:  # the folder appeared (another run made it) after the check above
            _fail(f"--out: {e}", 2)
        except (RunAborted, DiskFull) as e:
            _fail(str(e), 1)
    finally:
        if lock is not None:
            lock.release()
    bad = summary_errors(summary)
    if bad:
        _fail("; ".join(bad) + " (see error in episodes.jsonl)", 1)


def __getattr__(name: str):
    if name == "run_eval":  # eve_gym.eval.evaluate.run_eval, imported when first used (not by --help)
        from eve_gym.eval.evaluate import run_eval  # noqa: PLC0415  cli defers the implementation (the simulator) until after parsing

        return run_eval
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if __name__ == "__main__":
    main()
