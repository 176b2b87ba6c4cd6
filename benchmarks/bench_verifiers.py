"""Verifier-call throughput over 1, 2, 4 and 6 endpoints, each with its own concurrency C (figure 5).

Each loopback server answers after a fixed latency L with at most C requests in service (later
ones queue), a stand-in for a vLLM server with batch room C. One ``VLMClient`` over n such
endpoints sends a fixed batch of calls from one event loop (as ``VerifierEnsemble`` gathers a
replan's calls); the wall time against one endpoint over the time against n is the speed-up,
ideal n. The servers run in a child process, so the client's own cost is what is measured
(``client cpu s``). ``max_concurrency`` is the client's cap per endpoint (``eve-eval``'s
``--vlm-max-concurrency``, default 8), so its total room grows with the endpoints.

    python benchmarks/bench_verifiers.py [--latency 2.0] [--concurrency 8] [--endpoints 1 2 4 6] [--json out.json]
"""
from __future__ import annotations

import argparse
import asyncio
import time

import numpy as np
from _common import machine, servers_in_subprocess, write_json

from eve_gym.verifiers.client import VLMClient


async def _batch(client: VLMClient, n: int) -> float:
    img = np.zeros((56, 56, 3), np.uint8)
    t0 = time.perf_counter()
    try:
        await asyncio.gather(*[client.achat("pick one", [img], None) for _ in range(n)])
    finally:
        await client.aclose()
    return time.perf_counter() - t0


def run(latency: float, concurrency: int, endpoints: list[int], calls: int) -> dict:
    rows = []
    with servers_in_subprocess(max(endpoints), latency_s=latency, concurrency=concurrency) as urls:
        for n in endpoints:
            client = VLMClient(urls[:n], "bench", max_concurrency=concurrency, image_size=56, timeout_s=120)
            total_cap = getattr(client, "total_concurrency", concurrency)
            c0 = time.process_time()
            wall = asyncio.run(_batch(client, calls))
            rows.append({"endpoints": n, "calls": calls, "wall_s": wall, "client_cap": total_cap,
                         "client_cpu_s": time.process_time() - c0,
                         "ideal_wall_s": latency * -(-calls // (n * concurrency))})
    base = rows[0]["wall_s"]
    for r in rows:
        r["speedup"] = base / r["wall_s"]
        r["ideal_speedup"] = r["endpoints"] / rows[0]["endpoints"]
    return {"latency_s": latency, "concurrency": concurrency, "rows": rows}


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--latency", type=float, default=2.0)
    p.add_argument("--concurrency", type=int, default=8, help="C: each server's batch room and the client's "
                                                               "cap per endpoint")
    p.add_argument("--endpoints", type=int, nargs="+", default=[1, 2, 4, 6])
    p.add_argument("--calls", type=int, default=None, help="calls in the batch (default 2 x C x max endpoints)")
    p.add_argument("--json", default=None)
    a = p.parse_args()
    m = machine()
    print(f"machine: {m}")
    calls = a.calls or 2 * a.concurrency * max(a.endpoints)
    out = run(a.latency, a.concurrency, sorted(a.endpoints), calls)
    print(f"figure 5: {calls} calls, server latency L = {a.latency:.2f} s, concurrency C = {a.concurrency} per "
          "endpoint")
    print(f"{'endpoints':>9} {'client cap':>10} {'wall s':>8} {'ideal s':>8} {'speed-up':>8} {'ideal':>6} "
          f"{'client cpu s':>12}")
    for r in out["rows"]:
        print(f"{r['endpoints']:>9} {r['client_cap']:>10} {r['wall_s']:>8.2f} {r['ideal_wall_s']:>8.2f} "
              f"{r['speedup']:>7.2f}x {r['ideal_speedup']:>5.1f}x {r['client_cpu_s']:>12.2f}")
    write_json(a.json, {"machine": m, **out})
