"""The GPU check's Python part: steered vs nominal replan time at B envs, episodes per second, GPU memory.

On a CUDA machine (``scripts/gpu_check.sh``) it runs ManiSkill's batched GPU env (``--sim-backend
gpu``) with the policy on CUDA, for B = 1, 16, 64: the nominal arm (``base``: K candidates and the
monitor) and a steered arm (``always``: the oracle verifiers at every replan and guided
re-denoising), each for one batch of B episodes, and writes one JSON with, per (arm, B), the
median replan time, episodes per second, and the GPU memory (torch's peak, and the device's used
memory, which includes PhysX). ``--dry-run`` runs the same code on the CPU (``--sim-backend cpu``,
B = 1 and 2, short episodes): what a CPU machine can check of it (tests/test_gpu_check.py).

    python scripts/gpu_check.py --out gpu_check.json [--sizes 1 16 64] [--steps 50] [--num-candidates 40]
    python scripts/gpu_check.py --dry-run --out /tmp/gpu_check.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path


def _gpu_memory() -> dict:
    import torch

    if not torch.cuda.is_available():
        return {}
    free, total = torch.cuda.mem_get_info()
    return {
        "torch_peak_mb": round(torch.cuda.max_memory_allocated() / 2**20, 1),
        "device_used_mb": round((total - free) / 2**20, 1),
        "device_total_mb": round(total / 2**20, 1),
    }


def measure(
    task: str,
    arm: str,
    num_envs: int,
    *,
    steps: int,
    num_candidates: int,
    sim_backend: str,
    device: str,
    batched_rows: bool,
) -> dict:
    """One batch of ``num_envs`` episodes of ``arm``: replan times, episodes per second, memory."""
    import torch

    from eve_gym.eval.config import EvalConfig
    from eve_gym.eval.presets import ARMS
    from eve_gym.eval.runner import ArmRuntime, run_batch
    from eve_gym.wrappers import CandidateSampling, GuidedIncorporation
    from eve_gym.wrappers._util import find_wrapper

    cfg = EvalConfig(
        tasks=(task,),
        arms=(ARMS[arm],),
        episodes=num_envs,
        num_candidates=num_candidates,
        max_episode_steps=steps,
        audit=False,
        seed=1000,
        num_envs=num_envs,
        sim_backend=sim_backend,
        device=device,
    )
    if torch.cuda.is_available():
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    rt = ArmRuntime(task, cfg.arms[0], cfg, None)
    build_s = time.perf_counter() - t0
    for cls in (CandidateSampling, GuidedIncorporation):
        w = find_wrapper(rt.env, cls)
        if w is not None:
            w.batched_rows = batched_rows
    times: list[float] = []
    step = rt.env.step

    def timed(action):
        t = time.perf_counter()
        out = step(action)
        times.append(time.perf_counter() - t)
        return out

    rt.env.step = timed
    t1 = time.perf_counter()
    recs = run_batch(rt, list(range(num_envs)))
    run_s = time.perf_counter() - t1
    rt.close()
    errors = [r["error"].splitlines()[0] for r in recs if r["error"]]
    return {
        "arm": arm,
        "num_envs": num_envs,
        "build_s": round(build_s, 2),
        "run_s": round(run_s, 2),
        "replans": len(times),
        "replan_s_median": round(statistics.median(times), 4) if times else None,
        "episodes_per_s": round(len(recs) / run_s, 3),
        "successes": sum(bool(r["success_once"]) for r in recs),
        "errors": errors[:1],
        **_gpu_memory(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--task", default="PickCube-v1@qpos0.1")
    p.add_argument("--sizes", type=int, nargs="+", default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--num-candidates", type=int, default=None)
    p.add_argument(
        "--per-row-calls",
        action="store_true",
        help="one policy call per env row (eve-eval's default); default here: one batched call",
    )
    p.add_argument("--dry-run", action="store_true", help="the CPU backend, B = 1 and 2, short episodes")
    a = p.parse_args(argv)
    import torch

    if a.dry_run:
        backend, device = "cpu", "cpu"
        sizes, steps, k = a.sizes or [1, 2], a.steps or 8, a.num_candidates or 4
    else:
        if not torch.cuda.is_available():
            print("gpu_check: error: no CUDA device (use --dry-run on a CPU machine)", file=sys.stderr)
            return 2
        backend, device = "gpu", "cuda"
        sizes, steps, k = a.sizes or [1, 16, 64], a.steps or 50, a.num_candidates or 40
    out = {
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        },
        "task": a.task,
        "sim_backend": backend,
        "device": device,
        "steps": steps,
        "num_candidates": k,
        "batched_rows": not a.per_row_calls,
        "dry_run": a.dry_run,
        "rows": [],
    }
    for b in sizes:
        for arm in ("base", "always"):
            try:
                row = measure(
                    a.task,
                    arm,
                    b,
                    steps=steps,
                    num_candidates=k,
                    sim_backend=backend,
                    device=device,
                    batched_rows=not a.per_row_calls,
                )
            except Exception as e:  # noqa: BLE001 - one failed cell is reported, the others still run
                row = {"arm": arm, "num_envs": b, "errors": [f"{type(e).__name__}: {e}"]}
            out["rows"].append(row)
            print(json.dumps(row), flush=True)
            Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    for b in sizes:
        cells = {r["arm"]: r for r in out["rows"] if r["num_envs"] == b}
        nominal, steered = cells.get("base", {}), cells.get("always", {})
        if nominal.get("replan_s_median") and steered.get("replan_s_median"):
            ratio = steered["replan_s_median"] / nominal["replan_s_median"]
            print(
                f"B={b}: steered {steered['replan_s_median'] * 1e3:.0f} ms / nominal "
                f"{nominal['replan_s_median'] * 1e3:.0f} ms per replan = {ratio:.2f}x; episodes/s nominal "
                f"{nominal['episodes_per_s']}, steered {steered['episodes_per_s']}"
            )
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
