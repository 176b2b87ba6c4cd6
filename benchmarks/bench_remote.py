"""Per-replan overhead of a remote policy (eve-serve-policy on loopback) against the same policy in-process.

One replan of a steered stack costs one ``sample(obs, K)`` and, at an intervention, one
``guided_sample``. This script times, for the shipped PickCube-v1 diffusion checkpoint (B = 1):

* in-process ``sample(obs, K)`` and ``guided_sample``;
* the same calls through :class:`~eve_gym.policies.remote.RemoteChunkPolicy` against
  ``eve-serve-policy`` in another process on 127.0.0.1 (1 torch thread on both sides), and the part
  of that round trip not spent in the server's handler (``server_timing.infer_ms``);
* the round trip against a server whose policy returns zeros at once (transport and serialisation only);
* msgpack encoding + decoding of one K-candidate request and reply (serialisation alone).

Medians over ``--repeats`` after a warm-up; in-process and remote calls are interleaved so that a
change of load hits both. The wall times grow with other jobs' load on a shared machine; the
overhead rows (outside the server's handler, zero policy) much less than the sampling rows. About a
minute at the defaults on a quiet 2-core machine.

Usage::

    python benchmarks/bench_remote.py --num-candidates 40 --repeats 10 [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from eve_gym.policies import wire
from eve_gym.policies.factory import load_policy
from eve_gym.policies.remote import RemoteChunkPolicy

REPO = Path(__file__).resolve().parents[1]
CHECKPOINT = "PickCube-v1-diffusion"

ZERO_SERVER = """
import sys, threading, torch
from eve_gym.policies.base import GuidedSampleOutput
from eve_gym.policies.factory import load_policy
from eve_gym.policies.serve import PolicyServer
meta = load_policy(sys.argv[1]).metadata
class Zero:
    metadata = meta
    def sample(self, obs, k, *, generator=None, noise=None):
        return torch.zeros(obs.shape[0], k, meta.chunk_size, meta.action_dim)
    def guided_sample(self, obs, ref, *, guidance_scale, guidance_steps=None, mask=None, generator=None, noise=None):
        b = obs.shape[0]
        return GuidedSampleOutput(torch.zeros_like(ref), torch.zeros(b))
server = PolicyServer(Zero(), name="zero").start()
print(f"eve-serve-policy: serving zero on {server.url}", flush=True)
threading.Event().wait()
"""


def start(cmd: list[str]) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            text=True, cwd=REPO)
    for line in proc.stdout:
        if "eve-serve-policy: serving" in line:
            return proc, line.split(" on ")[1].split()[0]
    raise RuntimeError(f"server exited with {proc.wait()}")


def median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-candidates", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    k = args.num_candidates
    policy = load_policy(CHECKPOINT)
    m = policy.metadata
    obs = torch.randn(1, m.n_obs_steps, 42, generator=torch.Generator().manual_seed(0))
    ref = torch.zeros(1, m.chunk_size, m.action_dim)
    mask = torch.ones(1, m.chunk_size, m.action_dim, dtype=torch.bool)
    g = torch.Generator().manual_seed(0)
    print(f"machine: {os.cpu_count()} CPUs, {platform.python_version()}, torch {torch.__version__}, 1 thread; "
          f"policy {CHECKPOINT}, K={k}, B=1, median of {args.repeats}")

    rows: dict[str, float] = {}
    procs = []
    try:
        proc, url = start([sys.executable, "-m", "eve_gym.cli.serve_policy", "--policy", CHECKPOINT, "--port", "0",
                           "--torch-threads", "1"])
        procs.append(proc)
        remote = RemoteChunkPolicy(url)
        calls = {
            "sample": (lambda: policy.sample(obs, k, generator=g), lambda: remote.sample(obs, k, generator=g)),
            "guided_sample": (
                lambda: policy.guided_sample(obs, ref, guidance_scale=1.0, mask=mask, generator=g),
                lambda: remote.guided_sample(obs, ref, guidance_scale=1.0, mask=mask, generator=g)),
        }
        for name, (fn_local, fn_remote) in calls.items():
            # interleaved, so that a change of the machine's load hits both paths alike
            fn_local(), fn_remote()
            t_local, t_remote, outside = [], [], []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                fn_local()
                t1 = time.perf_counter()
                fn_remote()
                t2 = time.perf_counter()
                t_local.append(t1 - t0)
                t_remote.append(t2 - t1)
                outside.append(t2 - t1 - remote.last_server_timing["infer_ms"] / 1000.0)
            rows[f"in-process {name}"] = 1000.0 * statistics.median(t_local)
            rows[f"remote {name}"] = 1000.0 * statistics.median(t_remote)
            rows[f"  paired difference (remote - in-process) {name}"] = 1000.0 * statistics.median(
                r - t for r, t in zip(t_remote, t_local))
            rows[f"  outside the server's handler, {name}"] = 1000.0 * statistics.median(outside)
        remote.close()

        proc, url = start([sys.executable, "-c", ZERO_SERVER, CHECKPOINT])
        procs.append(proc)
        zero = RemoteChunkPolicy(url)
        rows["round trip, zero policy, sample K"] = median_ms(lambda: zero.sample(obs, k, generator=g), args.repeats)
        rows["round trip, zero policy, guided_sample"] = median_ms(
            lambda: zero.guided_sample(obs, ref, guidance_scale=1.0, mask=mask, generator=g), args.repeats)
        zero.close()
    finally:
        for p in procs:
            p.terminate()
            p.wait(timeout=10)

    req = {wire.OBS_STATE: obs.numpy(), wire.METHOD: "sample", wire.NUM_SAMPLES: k,
           wire.GENERATOR_STATE: g.get_state().numpy()}
    rep = {wire.ACTIONS: np.zeros((1, k, m.chunk_size, m.action_dim), np.float32),
           wire.GENERATOR_STATE: g.get_state().numpy()}
    rows["msgpack encode+decode, request and reply"] = median_ms(
        lambda: (wire.unpackb(wire.packb(req)), wire.unpackb(wire.packb(rep))), max(args.repeats, 100))
    size = len(wire.packb(req)) + len(wire.packb(rep))

    base = rows["in-process sample"]
    print(f"{'':52} {'ms':>9}")
    for name, ms in rows.items():
        print(f"{name:52} {ms:9.2f}")
    over = rows["  outside the server's handler, sample"]
    print(f"per-replan overhead of the remote path (sample K={k}, outside the server's handler): {over:.2f} ms "
          f"({100 * over / base:.1f}% of in-process {base:.1f} ms); zero-policy round trip "
          f"{rows['round trip, zero policy, sample K']:.2f} ms; bytes on the wire per sample: {size}; "
          f"load average {os.getloadavg()[0]:.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"num_candidates": k, "repeats": args.repeats, "ms": rows,
                                               "overhead_ms": over, "bytes": size,
                                               "load_average": os.getloadavg()[0]}, indent=2))


if __name__ == "__main__":
    main()
