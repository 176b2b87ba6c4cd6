"""Cost of the STAC score per replan, batched over B envs (K = 40, H = 16, A = 4, k = 8).

    python benchmarks/bench_stac.py
"""
from __future__ import annotations

import time

import torch

from eve_gym.ops.mmd import stac_score


def main() -> None:
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    print(f"{'B':>4} {'gamma':>7} {'ms / call':>10} {'ms / env':>9}")
    for gamma in (None, "median"):
        for b in (1, 8, 32):
            prev = torch.randn(b, 40, 16, 4, generator=g)
            curr = torch.randn(b, 40, 16, 4, generator=g)
            stac_score(prev, curr, 8, gamma=gamma, action_dims=[0, 1, 2])
            n = 20
            t0 = time.perf_counter()
            for _ in range(n):
                stac_score(prev, curr, 8, gamma=gamma, action_dims=[0, 1, 2])
            ms = (time.perf_counter() - t0) / n * 1e3
            print(f"{b:>4} {str(gamma):>7} {ms:>10.2f} {ms / b:>9.3f}")


if __name__ == "__main__":
    main()
