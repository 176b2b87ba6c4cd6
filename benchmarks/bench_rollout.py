"""Cost of one RolloutVerifier call (the privileged simulator verifier) on PickCube-v1 and Pendulum-v1.

A call saves the env's state, executes each of the K candidates' executed rows from it and restores it
after each: K x rows env steps plus K + 1 restores. Printed per env: the median wall time of a call,
per env step inside it, and of one plain env step outside it (the ratio is the save/restore overhead).

    nice -n 10 python benchmarks/bench_rollout.py [--calls 5] [--json out.json]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from _common import machine, median, write_json

from eve_gym.verifiers.base import VerifierInput, verify
from eve_gym.verifiers.rollout import RolloutVerifier


def _bench(name: str, env, k: int, h: int, rows: int, calls: int) -> dict:
    env.reset(seed=0)
    a = env.action_space.shape[-1]
    low, high = env.action_space.low.reshape(-1, a)[0], env.action_space.high.reshape(-1, a)[0]
    rng = np.random.default_rng(0)
    v = RolloutVerifier(env)
    call_s, step_s = [], []
    for _ in range(calls):
        cands = rng.uniform(low, high, (k, h, a)).astype(np.float32)
        inp = VerifierInput("", {}, {}, np.zeros(7), "default", low, high, candidates=cands,
                            meta={"env_idx": 0, "n_action_steps": rows})
        t0 = time.perf_counter()
        verify(v, inp)
        call_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        env.step(torch.as_tensor(cands[0, 0])[None])
        step_s.append(time.perf_counter() - t0)
    out = {"env": name, "K": k, "rows": rows, "state": v.state_kind, "call_s": round(median(call_s), 4),
           "per_env_step_ms": round(1e3 * median(call_s) / (k * rows), 3),
           "plain_step_ms": round(1e3 * median(step_s), 3)}
    print(f"{name:28s} K={k:3d} rows={rows}  call {out['call_s']:.3f} s  per step in call "
          f"{out['per_env_step_ms']:.2f} ms  plain step {out['plain_step_ms']:.2f} ms  ({v.state_kind})")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=5)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    from eve_gym.tasks.adapters import make_task_env

    m = machine()
    print(m)
    res = []
    _, pend = make_task_env("Pendulum-v1@mass1.5", "default")
    res.append(_bench("Pendulum-v1@mass1.5", pend, 16, 4, 2, args.calls))
    _, pick = make_task_env("PickCube-v1@qpos0.1", "pd_ee_delta_pos")
    try:
        res.append(_bench("PickCube-v1@qpos0.1", pick, 40, 16, 8, args.calls))
    finally:
        pick.close()
    if args.json:
        write_json(args.json, {"machine": m, "results": res})


if __name__ == "__main__":
    main()
