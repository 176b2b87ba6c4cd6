"""Wall and CPU time of an oracle-steered evaluation with and without the verifier camera's renders.

The oracle verifiers read no pixels (``uses_images = False``), so ``make_steered`` builds their inputs with
``images=False``: the framed camera is set up and its parameters read as for a render, without the two captures
per call. This runs one small evaluation twice in this process, the second time with the renders forced back on
(``eve_gym.stack.needs_images`` patched to say True), and prints both times, their ratio and whether the two runs'
records are the same (every field but the timings).

    nice -n 10 python benchmarks/bench_oracle_renders.py [--episodes 2] [--arm always] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path
from unittest import mock

from _common import comparable_records, machine, write_json

import eve_gym.stack
from eve_gym.eval.config import EvalConfig
from eve_gym.eval.evaluate import run_eval
from eve_gym.eval.presets import ARMS


def _run(cfg: EvalConfig, out: Path, *, renders: bool) -> tuple[float, float]:
    with mock.patch.object(
        eve_gym.stack, "needs_images", (lambda verifiers: True) if renders else eve_gym.stack.needs_images
    ):
        t0, c0 = time.perf_counter(), time.process_time()
        run_eval(dataclasses.replace(cfg, out=str(out)), argv=["bench"], progress=False)
        return time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--arm", default="always")
    p.add_argument("--task", default="PickCube-v1@qpos0.1")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    m = machine()
    print(m)
    cfg = EvalConfig(
        tasks=(args.task,),
        arms=(ARMS[args.arm],),
        episodes=args.episodes,
        num_candidates=40,
        audit=False,
        seed=1000,
        workers=1,
    )
    with tempfile.TemporaryDirectory() as d:
        (wall_r, cpu_r), (wall_n, cpu_n) = (
            _run(cfg, Path(d) / "renders", renders=True),
            _run(cfg, Path(d) / "none", renders=False),
        )
        same = comparable_records(Path(d) / "renders") == comparable_records(Path(d) / "none")
    out = {
        "task": args.task,
        "arm": args.arm,
        "episodes": args.episodes,
        "K": 40,
        "with_renders": {"wall_s": round(wall_r, 1), "cpu_s": round(cpu_r, 1)},
        "without": {"wall_s": round(wall_n, 1), "cpu_s": round(cpu_n, 1)},
        "ratio_wall": round(wall_r / wall_n, 2),
        "ratio_cpu": round(cpu_r / cpu_n, 2),
        "same_records": same,
    }
    print(
        f"{args.task} {args.arm} x{args.episodes} (K=40): with renders {wall_r:.1f} s wall / {cpu_r:.1f} s CPU, "
        f"without {wall_n:.1f} s / {cpu_n:.1f} s: {out['ratio_wall']}x wall, {out['ratio_cpu']}x CPU; "
        f"same records: {same}"
    )
    if args.json:
        write_json(args.json, {"machine": m, "results": [out]})


if __name__ == "__main__":
    main()
