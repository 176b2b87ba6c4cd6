"""Per-replan overhead of a remote policy (eve-serve-policy on loopback) against the same policy in-process.

One replan of a steered stack costs one ``sample(obs, K)`` and, at an intervention, one
``guided_sample``. This script times, for the shipped PickCube-v1 diffusion checkpoint (B = 1):

* in-process ``sample(obs, K)`` and ``guided_sample``;
* the same calls through :class:`~eve_gym.policies.remote.RemoteChunkPolicy` against
  ``eve-serve-policy`` in another process on 127.0.0.1 (1 torch thread on both sides), and the part
  of that round trip not spent in the server's handler (``server_timing.infer_ms``);
* the round trip against a server whose policy returns zeros at once (transport and serialisation only);
* msgpack encoding + decoding of one K-candidate request and reply (serialisation alone);
* the shipped pixel flow policy (PutCubeOnPlate-v1-pixel-flow, O = 2 frames of a 64 x 64 camera and
  25 of proprioception): in-process ``sample(obs, K)`` against the remote call with named uint8 fields
  (``observation/image`` 64 x 64 and, from a server started with ``--image-size 224``, 224 x 224,
  resized on both ends) and with today's flattened float32 ``observation/state`` (12,313 numbers a
  frame), with the bytes of each request and reply.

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

from eve_gym.policies import fields, wire
from eve_gym.policies.factory import load_policy
from eve_gym.policies.remote import RemoteChunkPolicy

REPO = Path(__file__).resolve().parents[1]
CHECKPOINT = "PickCube-v1-diffusion"
PIXEL = "PutCubeOnPlate-v1-pixel-flow"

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


def record_bytes(client: RemoteChunkPolicy) -> dict:
    """Wraps ``client``'s requests so that the bytes of the last request and reply are recorded."""
    sizes, request = {}, client._request

    def recorded(req: dict) -> dict:
        sizes["request"] = len(wire.packb(req))
        out = request(req)
        sizes["reply"] = len(wire.packb(out))
        return out

    client._request = recorded
    return sizes


def pixel_rows(k: int, repeats: int) -> tuple[dict, dict]:
    """ms per sample(obs, K) and bytes per request / reply: the pixel policy in-process and over the wire."""
    policy = load_policy(PIXEL)
    lay, m = policy.layout, policy.metadata
    g = torch.Generator().manual_seed(0)
    obs = torch.cat([torch.randn(1, m.n_obs_steps, lay.proprio_dim, generator=g),
                     torch.randint(0, 256, (1, m.n_obs_steps, lay.image_dim), generator=g).float()], -1)
    env = fields.EnvFields(lay.dim, lay, "put the red cube on the plate")
    procs, clients, sizes = [], {}, {}
    try:
        servers = {"named uint8 64 x 64": (), "named uint8 224 x 224": ("--image-size", "224"),
                   "named 64 x 64, plain infer only (K calls)": ("--methods", "infer"),
                   "pi0 stand-in via OpenPIAdapter (batched)": ("--openpi-stand-in",)}
        for label, extra in servers.items():
            proc, url = start([sys.executable, "-m", "eve_gym.cli.serve_policy", "--policy", PIXEL, "--port", "0",
                               "--torch-threads", "1", *extra])
            procs.append(proc)
            if not extra:
                flat = RemoteChunkPolicy(url)
                flat.inputs = None  # an old client: the flattened float32 observation/state
                clients["flattened float32 (12,313 a frame)"] = flat
            named = RemoteChunkPolicy(url)
            named.bind_fields(env)
            clients[label] = named
        for name, c in clients.items():
            sizes[name] = record_bytes(c)
        times = {"in-process": []} | {name: [] for name in clients}
        for fn in [lambda: policy.sample(obs, k, generator=g)] + [
                (lambda c=c: c.sample(obs, k, generator=g)) for c in clients.values()]:
            fn()  # warm-up
        for _ in range(repeats):  # interleaved: a change of load hits every path alike
            t0 = time.perf_counter()
            policy.sample(obs, k, generator=g)
            times["in-process"].append(time.perf_counter() - t0)
            for name, c in clients.items():
                t0 = time.perf_counter()
                c.sample(obs, k, generator=g)
                times[name].append(time.perf_counter() - t0)
        for c in clients.values():
            c.close()
    finally:
        for p in procs:
            p.terminate()
            p.wait(timeout=10)
    return {name: 1000.0 * statistics.median(t) for name, t in times.items()}, sizes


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
        state_bytes = record_bytes(remote)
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
            if name == "sample":
                state_sample = dict(state_bytes)  # the bytes of a sample request and its reply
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
    pix_ms, pix_bytes = pixel_rows(k, args.repeats)
    print(f"\nbytes per request / reply and ms per sample(obs, {k}), B = 1, loopback:")
    print(f"{'':48} {'request B':>10} {'reply B':>9} {'ms':>9}")
    print(f"{'state policy ' + CHECKPOINT + ', in-process':48} {'-':>10} {'-':>9} {rows['in-process sample']:9.1f}")
    print(f"{'  remote, observation/state float32':48} {state_sample['request']:>10} {state_sample['reply']:>9} "
          f"{rows['remote sample']:9.1f}")
    print(f"{'pixel policy ' + PIXEL + ', in-process':48} {'-':>10} {'-':>9} {pix_ms['in-process']:9.1f}")
    for name, b in pix_bytes.items():
        print(f"{'  remote, ' + name:48} {b['request']:>10} {b['reply']:>9} {pix_ms[name]:9.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"num_candidates": k, "repeats": args.repeats, "ms": rows,
                                               "overhead_ms": over, "bytes": size,
                                               "state_bytes": state_sample, "pixel_ms": pix_ms,
                                               "pixel_bytes": pix_bytes,
                                               "load_average": os.getloadavg()[0]}, indent=2))


if __name__ == "__main__":
    main()
