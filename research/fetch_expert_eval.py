"""Success rate of the scripted Fetch expert (eve_gym.tasks.fetch_expert) on the Fetch subtasks.

Run: ``.venv/bin/python research/fetch_expert_eval.py FetchPick-v1 --seeds 20`` (CPU, ~5 s per
episode). Prints one line per seed (first success step, success at the end) and the totals.
"""
from __future__ import annotations

import argparse

import gymnasium as gym


def main() -> None:
    import eve_gym.tasks.fetch_home  # noqa: F401  (registers the envs)
    from eve_gym.tasks.fetch_expert import FetchExpert

    p = argparse.ArgumentParser()
    p.add_argument("env")
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--first-seed", type=int, default=0)
    a = p.parse_args()
    env = gym.make(a.env, obs_mode="state", sim_backend="cpu", render_backend="cpu")
    once = end = 0
    for seed in range(a.first_seed, a.first_seed + a.seeds):
        env.reset(seed=seed)
        expert = FetchExpert(env)
        first, info = None, {}
        for t in range(getattr(env.spec, "max_episode_steps", None) or 200):
            *_, info = env.step(expert.act())
            if first is None and bool(info["success"][0]):
                first = t
        once += first is not None
        end += bool(info["success"][0])
        print(f"seed {seed}: first success step {first}, success at end {bool(info['success'][0])}", flush=True)
    print(f"{a.env}: success once {once}/{a.seeds}, success at end {end}/{a.seeds} "
          f"(seeds {a.first_seed}..{a.first_seed + a.seeds - 1})")
    env.close()


if __name__ == "__main__":
    main()
