"""Time K candidate chunks from one batched call against K calls of one candidate (CPU).

For each checkpoint (default: the shipped PickCube-v1 diffusion and flow-matching policies; an
untrained default-size DiffusionPolicy if none is shipped), prints the median wall and CPU time of
``sample(obs, K)`` and of K calls of ``sample(obs, 1)``, and their ratio, for each torch thread
count. CPU time (this process, all threads) does not grow with other jobs' load, wall time does.
Also prints the machine (nproc) and torch version. Well under a minute at the defaults.

Usage::

    python benchmarks/bench_sampling.py --num-candidates 40 --repeats 3 --threads 1 2 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from eve_gym.policies import factory
from eve_gym.policies.configuration import PolicyConfig
from eve_gym.policies.diffusion.modeling_diffusion import DiffusionPolicy


def load(name: str | None):
    names = factory.available_checkpoints()
    if name or names:
        name = name or names[0]
        return factory.load_policy(name), f"checkpoint {name}"
    cfg = PolicyConfig(obs_dim_raw=42, scheduler="ddim", num_inference_steps=10)
    torch.manual_seed(0)
    return DiffusionPolicy(cfg).eval(), f"untrained DiffusionPolicy down_dims={cfg.down_dims}"


def median_time(fn, repeats: int) -> tuple[float, float]:
    """Median (wall, CPU) seconds of ``fn()`` after one warm-up call."""
    fn()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        start, c0 = time.perf_counter(), time.process_time()
        fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - start)
    return statistics.median(wall), statistics.median(cpu)


def bench(policy, what: str, k: int, repeats: int, threads_list: list[int]) -> list[dict]:
    cfg = policy.config
    print(
        f"policy: {what}; {cfg.policy_type}, {cfg.scheduler.upper()}-{cfg.num_inference_steps}, "
        f"H={cfg.chunk_size}, A={cfg.action_dim}, "
        f"{sum(p.numel() for p in policy.net.parameters()) / 1e6:.2f} M parameters"
    )
    obs = torch.randn(1, cfg.n_obs_steps, cfg.obs_dim_raw, generator=torch.Generator().manual_seed(0))
    rows = []
    old = torch.get_num_threads()
    try:
        for threads in threads_list:
            torch.set_num_threads(threads)
            g = torch.Generator().manual_seed(0)
            batched = median_time(lambda g=g: policy.sample(obs, k, generator=g), repeats)
            looped = median_time(lambda g=g: [policy.sample(obs, 1, generator=g) for _ in range(k)], repeats)
            row = {"policy": what, "policy_type": cfg.policy_type, "threads": threads, "K": k,
                   "batched_wall_s": batched[0], "looped_wall_s": looped[0], "batched_cpu_s": batched[1],
                   "looped_cpu_s": looped[1], "speedup_wall": looped[0] / batched[0],
                   "speedup_cpu": looped[1] / batched[1]}
            rows.append(row)
            print(
                f"threads={threads}: K={k} in one call {batched[0] * 1e3:8.1f} ms (cpu {batched[1] * 1e3:.1f}) | "
                f"{k} calls of K=1 {looped[0] * 1e3:8.1f} ms (cpu {looped[1] * 1e3:.1f}) | loop / batched = "
                f"{row['speedup_wall']:5.1f}x (cpu {row['speedup_cpu']:.1f}x)"
            )
    finally:
        torch.set_num_threads(old)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", nargs="+", default=None,
                        help="shipped names or folders (default: PickCube-v1-diffusion and PickCube-v1-flow)")
    parser.add_argument("--num-candidates", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, nargs="+", default=[1])
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    print(
        f"machine: {platform.machine()}, nproc={os.cpu_count()}, load avg {os.getloadavg()[0]:.2f}; "
        f"torch {torch.__version__}"
    )
    shipped = factory.available_checkpoints()
    names = args.checkpoints or [n for n in ("PickCube-v1-diffusion", "PickCube-v1-flow") if n in shipped] or [None]
    rows = []
    for name in names:
        policy, what = load(name)
        rows += bench(policy, what, args.num_candidates, args.repeats, args.threads)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"load_avg_1min": os.getloadavg()[0], "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
