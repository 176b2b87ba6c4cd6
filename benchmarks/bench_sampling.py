"""Time K candidate chunks from one batched call against K calls of one candidate (DDIM, CPU).

Loads the first shipped checkpoint if there is one (``eve_gym/checkpoints/*/``), else builds an
untrained default-size DiffusionPolicy (down_dims [32, 64, 128], 10 DDIM steps, PickCube-v1's 42-D
state), and prints the median wall time of ``sample(obs, K)`` and of K calls of ``sample(obs, 1)``,
and their ratio, for each torch thread count. Also prints the machine (nproc) and torch version.
The whole run takes well under a minute at the defaults.

Usage::

    python benchmarks/bench_sampling.py --num-candidates 40 --repeats 3 --threads 1 2
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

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


def median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="shipped name or folder (default: first shipped)")
    parser.add_argument("--num-candidates", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()

    policy, what = load(args.checkpoint)
    cfg, k = policy.config, args.num_candidates
    print(
        f"machine: {platform.machine()}, nproc={os.cpu_count()}, load avg {os.getloadavg()[0]:.2f}; "
        f"torch {torch.__version__}"
    )
    print(
        f"policy: {what}; {cfg.policy_type}, {cfg.scheduler.upper()}-{cfg.num_inference_steps}, "
        f"H={cfg.chunk_size}, A={cfg.action_dim}, "
        f"{sum(p.numel() for p in policy.net.parameters()) / 1e6:.2f} M parameters"
    )
    obs = torch.randn(1, cfg.n_obs_steps, cfg.obs_dim_raw, generator=torch.Generator().manual_seed(0))
    old = torch.get_num_threads()
    try:
        for threads in args.threads:
            torch.set_num_threads(threads)
            g = torch.Generator().manual_seed(0)
            batched = median_time(lambda g=g: policy.sample(obs, k, generator=g), args.repeats)
            looped = median_time(
                lambda g=g: [policy.sample(obs, 1, generator=g) for _ in range(k)], args.repeats
            )
            print(
                f"threads={threads}: K={k} in one call {batched * 1e3:8.1f} ms | {k} calls of K=1 "
                f"{looped * 1e3:8.1f} ms | loop / batched = {looped / batched:5.1f}x"
            )
    finally:
        torch.set_num_threads(old)


if __name__ == "__main__":
    main()
