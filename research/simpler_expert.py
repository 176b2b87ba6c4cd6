"""Scripted-expert success and demo-recording cost on the SimplerEnv-style tasks (docs/simpler.md).

    python research/simpler_expert.py --seeds 20                      # success per task, seeds 0..19
    python research/simpler_expert.py --seeds 20 --tasks PutCubeOnPlate-v1@light1+tabletex1+bg1+distract4+pcam0.03
    python research/simpler_expert.py --demo-cost 20                  # recording cost, state vs rgb obs

Success: ``success`` at some step (released on the target); grasp: ``ever_grasped`` (SimplerEnv's
partial success). The demo cost records ``--demo-cost`` episodes through ManiSkill's RecordEpisode
(as ``eve-demos`` does) into a temporary folder and reports CPU and wall seconds per episode,
env construction excluded (printed apart), and the file size per episode.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path


def success(tasks: list[str], seeds: int) -> list[dict]:
    from eve_gym.tasks.adapters import make_task_env
    from eve_gym.tasks.simpler_expert import run_expert_episode

    rows = []
    for name in tasks:
        task, env = make_task_env(name, "pd_ee_delta_pos")
        c0, w0 = time.process_time(), time.perf_counter()
        res = [run_expert_episode(env, s, task.horizon) for s in range(seeds)]
        env.close()
        rows.append({"task": name, "seeds": f"0..{seeds - 1}", "success": sum(r["success_once"] for r in res),
                     "grasped": sum(r["ever_grasped"] for r in res), "n": seeds,
                     "mean_steps": round(sum(r["steps"] for r in res) / seeds, 1),
                     "cpu_s_per_ep": round((time.process_time() - c0) / seeds, 3),
                     "wall_s_per_ep": round((time.perf_counter() - w0) / seeds, 3)})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def demo_cost(env_id: str, n: int) -> list[dict]:
    import gymnasium as gym
    from mani_skill.utils.wrappers.record import RecordEpisode

    from eve_gym.tasks.simpler_expert import run_expert_episode

    rows = []
    for obs_mode in ("state", "rgb"):
        with tempfile.TemporaryDirectory() as tmp:
            c0, w0 = time.process_time(), time.perf_counter()
            env = gym.make(env_id, obs_mode=obs_mode, control_mode="pd_ee_delta_pos", sim_backend="cpu",
                           render_backend="cpu", max_episode_steps=160)
            env = RecordEpisode(env, tmp, save_trajectory=True, trajectory_name="t", save_video=False,
                                save_on_reset=False, record_reward=True)
            build = (time.process_time() - c0, time.perf_counter() - w0)
            c0, w0 = time.process_time(), time.perf_counter()
            kept, steps = 0, 0
            for s in range(n):
                r = run_expert_episode(env, s, 160)
                env.flush_trajectory(save=r["success_once"])
                kept, steps = kept + r["success_once"], steps + r["steps"]
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            env.close()
            size = os.path.getsize(Path(tmp) / "t.h5")
        rows.append({"env": env_id, "obs_mode": obs_mode, "episodes": n, "kept": kept, "steps": steps,
                     "cpu_s_per_ep": round(cpu / n, 3), "wall_s_per_ep": round(wall / n, 3),
                     "ms_per_step_cpu": round(1000 * cpu / steps, 1), "build_cpu_s": round(build[0], 2),
                     "build_wall_s": round(build[1], 2), "kb_per_ep": round(size / 1024 / n, 1),
                     "load_avg_1min": round(os.getloadavg()[0], 2)})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv: list[str] | None = None) -> None:
    from eve_gym.tasks.simpler_scene import SIMPLER_IDS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=list(SIMPLER_IDS))
    p.add_argument("--seeds", type=int, default=0, help="expert episodes per task (seeds 0..N-1)")
    p.add_argument("--demo-cost", type=int, default=0, help="episodes to record per obs mode")
    p.add_argument("--demo-env", default="PutCubeOnPlate-v1")
    a = p.parse_args(argv)
    if a.seeds:
        success(a.tasks, a.seeds)
    if a.demo_cost:
        demo_cost(a.demo_env, a.demo_cost)


if __name__ == "__main__":
    main()
