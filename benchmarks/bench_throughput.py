"""Responses/s of the whole steered stack against the number of envs in flight, and the memory of N envs.

Figure 4: N real PickCube-v1 steered stacks (shipped diffusion policy, K candidates, Pivot +
Primitive through the real VLM client, verified at every replan, guided re-denoising) step in N
threads of one process (``eve_gym.eval.executors.InFlightEnvs``: one thread computes at a time,
a thread gives the CPU up while its verifiers wait) against one loopback server that answers
after L seconds with at most C requests in service. Responses/s are the server's answers in a
window after a warm-up, over the ideal min(N x J, C) / L (J = 2 verifiers per replan). The
machine's own ceiling is printed beside it: answers per second of compute (the lock's busy time),
i.e. what this CPU could sustain if the server answered at once.

Figure 6: resident memory with 1, 10, 20 and 40 steered envs in the process, each measured after
all of them have run for the window.

    python benchmarks/bench_throughput.py [--latency 8] [--concurrency 16] [--envs 1 10 20 40] [--json out.json]
"""
from __future__ import annotations

import argparse
import time

import torch
from _common import LimitedVLMServer, build_stack, machine, peak_rss_mb, rss_mb, write_json

from eve_gym.eval.executors import ComputeLock, InFlightEnvs, release_while_waiting
from eve_gym.wrappers import nominal_chunk


def _verifiers(env) -> list:
    return env.get_wrapper_attr("verifiers")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--latency", type=float, default=8.0, help="server latency L, seconds")
    p.add_argument("--concurrency", type=int, default=16, help="server concurrency C")
    p.add_argument("--envs", type=int, nargs="+", default=[1, 10, 20, 40])
    p.add_argument("--num-candidates", type=int, default=40)
    p.add_argument("--window", type=float, default=None,
                   help="measurement window, s (default 2 L; twice that below 4 envs)")
    p.add_argument("--slots", type=int, default=1, help="threads computing at once")
    p.add_argument("--json", default=None)
    a = p.parse_args()
    torch.set_num_threads(1)
    m = machine()
    print(f"machine: {m}")
    window = a.window or 2 * a.latency
    lock = ComputeLock(a.slots)
    stacks, rows, memory = [], [], {}
    rss0 = rss_mb()
    policy = None
    with LimitedVLMServer(latency_s=a.latency, concurrency=a.concurrency) as server:
        print(f"figure 4: server L = {a.latency:.1f} s, C = {a.concurrency}; K = {a.num_candidates}; "
              f"window {window:.0f} s after every env has replanned once")
        print(f"{'envs':>5} {'resp/s':>8} {'ideal':>7} {'ratio':>6} {'cpu ceiling':>11} {'ratio':>6} "
              f"{'busy':>5} {'in flight':>9} {'RSS MB':>7} {'build s':>7}")
        for n in sorted(a.envs):
            t_build = time.perf_counter()
            while len(stacks) < n:
                env, policy, _ = build_stack(verifiers="ensemble", base_urls=[server.base_url], policy=policy,
                                             num_candidates=a.num_candidates, max_concurrency=64)
                release_while_waiting(_verifiers(env), lock)
                stacks.append(env)
            t_build = time.perf_counter() - t_build
            pool = InFlightEnvs(stacks[:n], lock, nominal_chunk)
            t_go = time.perf_counter()
            pool.start()
            while min(pool.replans) < 1 and not pool.errors:  # warm-up: every env has replanned once
                time.sleep(0.1)
            busy0, t0 = lock.busy_s, time.perf_counter()
            server.max_in_flight = 0
            w = window if n >= 4 else 2 * window  # few envs answer in bursts of 2: a longer window
            time.sleep(w)
            busy, t1 = lock.busy_s - busy0, time.perf_counter()
            counts = pool.stop()
            memory[n] = rss_mb()  # every one of the n envs has run (rendered, sampled, been verified)
            answers = server.answered_between(t0, t1)
            rate = answers / (t1 - t0)
            ideal = min(2 * n, a.concurrency) / a.latency
            # answers per second the CPU could sustain: answers in the window per second the lock was held
            ceiling = answers / busy * a.slots if busy > 0 else float("inf")
            row = {"envs": n, "responses_per_s": rate, "ideal": ideal, "ratio": rate / ideal,
                   "cpu_ceiling": ceiling, "ratio_vs_min_ideal_ceiling": rate / min(ideal, ceiling),
                   "busy_fraction": busy / w, "window_s": w, "max_in_flight": server.max_in_flight,
                   "warmup_s": t0 - t_go, "replans": sum(counts["replans"]), "rss_mb": memory[n],
                   "build_s": t_build, "errors": counts["errors"]}
            rows.append(row)
            print(f"{n:>5} {rate:>8.2f} {ideal:>7.2f} {row['ratio']:>6.2f} {ceiling:>11.2f} "
                  f"{row['ratio_vs_min_ideal_ceiling']:>6.2f} {row['busy_fraction']:>5.2f} {server.max_in_flight:>9} "
                  f"{memory[n]:>7.0f} "
                  f"{t_build:>7.1f}", flush=True)
            for err in row["errors"]:
                print("  error:", err)
        for env in stacks:
            env.close()
    ns = sorted(memory)
    per_env = (memory[ns[-1]] - memory[ns[0]]) / (ns[-1] - ns[0]) if len(ns) > 1 else float("nan")
    print(f"figure 6: RSS {rss0:.0f} MB before any env; " + ", ".join(f"{n} envs {memory[n]:.0f} MB" for n in ns)
          + f"; {per_env:.0f} MB per extra env; peak {peak_rss_mb():.0f} MB")
    write_json(a.json, {"machine": m, "latency_s": a.latency, "concurrency": a.concurrency,
                        "num_candidates": a.num_candidates, "window_s": window, "slots": a.slots, "rows": rows,
                        "memory_mb": {"before": rss0, **{str(n): memory[n] for n in ns}},
                        "per_extra_env_mb": per_env, "peak_rss_mb": peak_rss_mb()})


if __name__ == "__main__":
    main()
