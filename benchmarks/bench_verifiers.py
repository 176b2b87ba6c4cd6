"""Verifier-call throughput: concurrent requests from N envs against 1 or 2 loopback VLM servers.

Each scripted server answers after a fixed latency L (a stand-in for a VLM's generation time), so
the printed ratios isolate what eve_gym's client adds: concurrency within one replan (all envs x
verifiers in one event loop), the concurrency limit, and least-loaded routing across servers.
Prints wall time per batch of N requests and the speed-up over sequential calls (N * L).

    python benchmarks/bench_verifiers.py [--latency 0.2] [--envs 1 8 32]
"""
from __future__ import annotations

import argparse
import asyncio
import time

import numpy as np

from eve_gym.testing import ScriptedVLMServer
from eve_gym.verifiers.client import VLMClient


async def _batch(client: VLMClient, n: int) -> float:
    img = np.zeros((64, 64, 3), np.uint8)
    t0 = time.perf_counter()
    await asyncio.gather(*[client.achat("pick one", [img], None) for _ in range(n)])
    return time.perf_counter() - t0


def run(latency: float, envs: list[int], concurrency: int) -> None:
    print(f"scripted VLM latency L = {latency:.2f} s, client max_concurrency = {concurrency} per client")
    print(f"{'servers':>7} {'requests':>8} {'wall s':>8} {'sequential s':>12} {'speed-up':>8}")
    for n_servers in (1, 2):
        servers = [ScriptedVLMServer(replies=["valid"], latency_s=latency) for _ in range(n_servers)]
        for s in servers:
            s.__enter__()
        try:
            for n in envs:
                client = VLMClient([s.base_url for s in servers], "bench", max_concurrency=concurrency,
                                   image_size=56, timeout_s=30)

                async def go(client=client, n=n):
                    try:
                        return await _batch(client, n)
                    finally:
                        await client.aclose()

                wall = asyncio.run(go())
                seq = n * latency
                print(f"{n_servers:>7} {n:>8} {wall:>8.2f} {seq:>12.2f} {seq / wall:>8.1f}x")
        finally:
            for s in servers:
                s.__exit__(None, None, None)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--latency", type=float, default=0.2)
    p.add_argument("--envs", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--concurrency", type=int, default=16)
    a = p.parse_args()
    run(a.latency, a.envs, a.concurrency)
