"""Episodes per minute and policy calls per replan: B envs in one stack against B envs in B processes.

For each B it runs the same E episodes (seeds 1000.., the same arm, horizon and K) three ways and
prints the ratios measured in this one run:

* ``stack``: ``--num-envs B`` in one process (``eve_gym.eval.runner.run_batch``), the shipped
  setting: one policy call per env row and replan, so that every record is bitwise the one the
  episode gives alone (``tests/eval/test_num_envs.py``);
* ``ideal``: the same stack with one batched policy call of B x K per replan (``batched_rows``:
  each row's noise from its own generator, the network's rounding may differ by ~1e-6);
* ``procs``: ``--workers B`` processes of one env each (``eve_gym.eval.evaluate.run_eval``).

Every figure includes building the envs and the policy (the processes also pay their start-up);
"run only" leaves the stack's build out (B envs take B builds, which a short run does not amortise).
Policy calls per replan count ``policy.sample`` and ``policy.guided_sample`` calls per sampling
event of the batch (a step of the B rows, or a reset, full or of the rows whose episode ended):
ideal 1 sample call, plus 1 guided call when a row is steered. A warm-up episode runs first.

    python benchmarks/bench_batch.py [--sizes 1 2 4 8] [--episodes 8] [--steps 32] [--num-candidates 16]
                                     [--arm base] [--task PickCube-v1@qpos0.1] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time

import torch
from _common import machine, write_json

from eve_gym.eval.config import EvalConfig
from eve_gym.eval.presets import ARMS


def _counting(policy, counts: dict) -> None:
    for name in ("sample", "guided_sample"):
        inner = getattr(policy, name, None)
        if inner is None:
            continue

        def counted(*a, _inner=inner, _name=name, **k):
            counts[_name] += 1
            return _inner(*a, **k)

        setattr(policy, name, counted)


def run_stack(cfg: EvalConfig, batched: bool) -> dict:
    """E episodes in one process with B = cfg.num_envs; (episodes/min, calls per replan)."""
    from eve_gym.eval.runner import ArmRuntime, run_batch
    from eve_gym.wrappers import CandidateSampling, GuidedIncorporation
    from eve_gym.wrappers._util import find_wrapper

    t0 = time.perf_counter()
    rt = ArmRuntime(cfg.tasks[0], cfg.arms[0], cfg, None)
    build_s = time.perf_counter() - t0
    for cls in (CandidateSampling, GuidedIncorporation):
        w = find_wrapper(rt.env, cls)
        if w is not None:
            w.batched_rows = batched
    counts = {"sample": 0, "guided_sample": 0, "replans": 0}
    _counting(rt.policy, counts)
    step = rt.env.step

    def counted_step(action):
        counts["replans"] += 1
        return step(action)

    reset = rt.env.reset

    def counted_reset(**kw):
        counts["replans"] += 1  # a reset samples too (a partial one, its rows only)
        return reset(**kw)

    rt.env.step, rt.env.reset = counted_step, counted_reset
    recs = run_batch(rt, list(range(cfg.episodes)))
    rt.close()
    wall = time.perf_counter() - t0
    errors = [r["error"] for r in recs if r["error"]]
    if errors:
        raise RuntimeError(errors[0])
    replans = max(counts["replans"], 1)
    return {
        "wall_s": wall,
        "build_s": build_s,
        "episodes_per_min": 60 * len(recs) / wall,
        "run_episodes_per_min": 60 * len(recs) / (wall - build_s),
        "calls_per_replan": (counts["sample"] + counts["guided_sample"]) / replans,
        "sample_calls_per_replan": counts["sample"] / replans,
        "successes": sum(r["success_once"] for r in recs),
    }


def run_procs(cfg: EvalConfig, workers: int) -> dict:
    from eve_gym.eval.evaluate import run_eval

    with tempfile.TemporaryDirectory() as out:
        c = dataclasses.replace(cfg, num_envs=1, workers=workers, out=out)
        t0 = time.perf_counter()
        summary = run_eval(c, argv=["bench_batch"], progress=False)
        wall = time.perf_counter() - t0
    n = sum(e["success"]["n"] for arms in summary["per_task"].values() for e in arms.values())
    return {"wall_s": wall, "episodes_per_min": 60 * n / wall}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--steps", type=int, default=32, help="episode horizon (env steps)")
    p.add_argument("--num-candidates", type=int, default=16)
    p.add_argument("--arm", default="base")
    p.add_argument("--task", default="PickCube-v1@qpos0.1")
    p.add_argument("--json", default=None)
    a = p.parse_args()
    torch.set_num_threads(1)
    base = EvalConfig(
        tasks=(a.task,),
        arms=(ARMS[a.arm],),
        episodes=a.episodes,
        num_candidates=a.num_candidates,
        max_episode_steps=a.steps,
        audit=False,
        seed=1000,
        torch_threads=1,
    )
    m = machine()
    print(
        f"machine: {m['cpu']} x{m['nproc']}, torch {m['torch']}, load {m['load_avg_1min']}; {a.task}, arm "
        f"{a.arm}, {a.episodes} episodes of {a.steps} steps, K={a.num_candidates}, oracle verifiers"
    )
    run_stack(dataclasses.replace(base, episodes=1), batched=False)  # warm-up: imports, first build, caches
    rows = []
    for b in a.sizes:
        cfg = dataclasses.replace(base, num_envs=b)
        stack, ideal = run_stack(cfg, batched=False), run_stack(cfg, batched=True)
        procs = run_procs(base, b)
        rows.append({"B": b, "stack": stack, "ideal": ideal, "procs": procs})
        print(
            f"B={b}: stack {stack['episodes_per_min']:.1f} ep/min ({stack['calls_per_replan']:.2f} calls/replan), "
            f"ideal {ideal['episodes_per_min']:.1f} ep/min ({ideal['calls_per_replan']:.2f} calls/replan), "
            f"{b} procs {procs['episodes_per_min']:.1f} ep/min",
            flush=True,
        )
    one = rows[0]["stack"]["episodes_per_min"]
    print(
        "\n| B | stack: ep/min (x B=1) | stack: run only | stack: policy calls / replan | ideal: ep/min (x stack) "
        "| ideal: run only | ideal: calls / replan | B procs: ep/min (stack / procs) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        s, i, q = r["stack"], r["ideal"], r["procs"]
        print(
            f"| {r['B']} | {s['episodes_per_min']:.1f} ({s['episodes_per_min'] / one:.2f}x) | "
            f"{s['run_episodes_per_min']:.1f} | {s['calls_per_replan']:.2f} | {i['episodes_per_min']:.1f} "
            f"({i['episodes_per_min'] / s['episodes_per_min']:.2f}x) | {i['run_episodes_per_min']:.1f} | "
            f"{i['calls_per_replan']:.2f} | {q['episodes_per_min']:.1f} "
            f"({s['episodes_per_min'] / q['episodes_per_min']:.2f}x) |"
        )
    write_json(a.json, {"machine": m, "args": vars(a), "rows": rows})


if __name__ == "__main__":
    main()
