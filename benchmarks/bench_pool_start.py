"""Wall and CPU time of a two-worker evaluation whose workers fork from a preloaded server, against spawned ones.

``eve-eval --workers N`` runs its episodes in an :class:`~eve_gym.eval.pool.EpisodePool`, whose workers fork from
a fork server that imported the evaluation stack once (``eve_gym.eval.worker.PRELOAD``) instead of each importing
torch, ManiSkill and diffusers again as a spawned process does; a worker lost to a crash is replaced the same way.
This runs one small evaluation with ``--workers 2``, twice, each in a fresh interpreter: once with the workers
spawned (``eve_gym.eval.pool.default_start_method`` patched to say "spawn"), once as shipped. Two of its
episodes kill their worker (``eve_gym.testing.faults.FaultyEpisodes``), so each run starts four workers. It
prints each run's wall time, the CPU time of its whole process tree (the evaluation, its workers, the fork
server), their ratios and whether the records are the same (every field but the timings).

    nice -n 10 python benchmarks/bench_pool_start.py [--episodes 6] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing.forkserver
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

from _common import comparable_records, machine, write_json

KILLED = frozenset({1, 3})  # the episodes that kill their worker (SIGKILL after one step)


def _child(method: str, out: str, episodes: int) -> None:
    """One evaluation in this (fresh) process; its workers started by ``method``."""
    import eve_gym.eval.pool
    from eve_gym.eval.config import EvalConfig
    from eve_gym.eval.evaluate import run_eval
    from eve_gym.eval.presets import ARMS
    from eve_gym.testing.faults import FaultyEpisodes

    cfg = EvalConfig(
        tasks=("PickCube-v1",),
        arms=(ARMS["base"],),
        episodes=episodes,
        num_candidates=4,
        max_episode_steps=24,
        workers=2,
        audit=False,
        seed=1000,
        out=out,
    )
    with mock.patch.object(eve_gym.eval.pool, "default_start_method", lambda: method):
        run_eval(cfg, argv=["bench"], progress=False, episode_fn=FaultyEpisodes(kill=KILLED, after_steps=1))
    if method == "forkserver":  # wait for the fork server, so that its CPU time (and its workers') is counted
        multiprocessing.forkserver._forkserver._stop()


def _run(method: str, out: Path, episodes: int) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, __file__, "--child", method, "--out", str(out), "--episodes", str(episodes)], check=True
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--json", default=None)
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        _child(args.child, args.out, args.episodes)
        return
    m = machine()
    print(m)
    with tempfile.TemporaryDirectory() as d:
        (wall_s, cpu_s), (wall_f, cpu_f) = (_run(k, Path(d) / k, args.episodes) for k in ("spawn", "forkserver"))
        a, b = comparable_records(Path(d) / "spawn"), comparable_records(Path(d) / "forkserver")
        same = a == b
        errors = sorted(k[2] for k, r in b.items() if json.loads(r)["error"])
    out = {
        "task": "PickCube-v1",
        "arm": "base",
        "episodes": args.episodes,
        "K": 4,
        "max_episode_steps": 24,
        "workers": 2,
        "killed_episodes": sorted(KILLED),
        "spawn": {"wall_s": round(wall_s, 1), "cpu_s": round(cpu_s, 1)},
        "forkserver": {"wall_s": round(wall_f, 1), "cpu_s": round(cpu_f, 1)},
        "ratio_wall": round(wall_s / wall_f, 2),
        "ratio_cpu": round(cpu_s / cpu_f, 2),
        "same_records": same,
        "error_records": errors,
    }
    print(json.dumps(out))
    print(
        f"PickCube-v1 base x{args.episodes} (K=4, 24 steps, --workers 2, episodes {sorted(KILLED)} kill their "
        f"worker): spawned workers {wall_s:.1f} s wall / {cpu_s:.1f} s CPU, forked from the preloaded server "
        f"{wall_f:.1f} s / {cpu_f:.1f} s: {out['ratio_wall']}x wall, {out['ratio_cpu']}x CPU; same records: {same}"
    )
    if args.json:
        write_json(args.json, {"machine": m, "results": [out]})


if __name__ == "__main__":
    main()
