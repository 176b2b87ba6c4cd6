"""Why best-of-40 barely pays on FetchPick-v1@qpos1.0: the K candidates, decoded, and the oracle's ranking (CPU).

Runs the shipped FetchPick-v1-flow policy on ``--task`` at ``--seeds``, drawing K = ``--k`` chunks at every
replan (the steered stack's draw: ``policy.sample(history, K)``) and executing either candidate 0 (``--execute
nominal``, the base policy's behaviour) or the oracle Pivot's best-of-K choice (``--execute ceiling``: the
``ceiling`` arm's ``pivot_costs`` over all K decoded paths, the chosen chunk executed as sampled). At every
replan it records, from the privileged state and the decoder (``eve_gym.robots.fetch_decoder``):

* the phase, the TCP's distance to the phase target and to the cube (x-y), the gripper state;
* where the K decoded paths end after the executed rows: their spread (RMS about their mean, m), the
  nominal's and the best candidate's distance to the target, the smallest over the K (any candidate
  that gets there) and over all path points;
* the fraction of the K candidates that close the gripper within the executed rows;
* the rank the oracle's cost gives the candidate whose decoded endpoint is closest to the target;
* after execution, the decoder error: the executed chunk's decoded TCP path against the simulated TCP
  at each of the executed steps (max over the chunk, m), with the calibrated and the commanded model;
* the base's distance to the cube and its heading error (the mobile part of the reach).

    PYTHONPATH=. python research/fetch_diagnosis.py --seeds 1005 1019 --execute ceiling --json /tmp/fd.json

Prints one line per replan and a summary per episode; ``--json`` writes every replan's numbers, ``--from-json``
prints the summaries of such a file again.
"""

from __future__ import annotations

import argparse
import collections
import json

import numpy as np
import torch

from eve_gym.policies.factory import load_policy
from eve_gym.robots.fetch_decoder import COMMANDED, FetchPathDecoder
from eve_gym.tasks.adapters import make_task_env
from eve_gym.verifiers.oracle import pivot_costs


def _np(x):
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def replan_numbers(chunks, paths, state, target, want, phase, off, n, grip_row=7):
    """The per-replan numbers of the module doc from K chunks (K, H, 13) and their decoded paths (K, P, 3)."""
    ends = paths[:, n]
    d_end = np.linalg.norm(ends - target, axis=-1)
    d_any = np.linalg.norm(paths[:, 1:] - target, axis=-1).min(1)
    cube = np.asarray(state["obj"])
    xy_end = np.linalg.norm(ends[:, :2] - cube[:2], axis=-1)
    costs = pivot_costs(paths, chunks[:, off:, grip_row], target, want, phase, state)
    best = int(np.argmin(costs))
    closest = int(np.argmin(d_end))
    rank_closest = int((costs < costs[closest]).sum())
    tcp = np.asarray(state["tcp"])
    return {
        "phase": phase,
        "tcp_target_m": float(np.linalg.norm(tcp - target)),
        "tcp_cube_xy_m": float(np.linalg.norm(tcp[:2] - cube[:2])),
        "tcp_above_cube_m": float(tcp[2] - cube[2]),
        "gripper_open": bool(state["gripper_open"]),
        "spread_m": float(np.sqrt(((ends - ends.mean(0)) ** 2).sum(-1).mean())),
        "end_nominal_m": float(d_end[0]),
        "end_best_m": float(d_end[best]),
        "end_min_m": float(d_end.min()),
        "any_point_min_m": float(d_any.min()),
        "xy_end_min_m": float(xy_end.min()),
        "xy_end_nominal_m": float(xy_end[0]),
        "tcp_progress_nominal_m": float(np.linalg.norm(tcp - target) - d_end[0]),
        "tcp_progress_best_m": float(np.linalg.norm(tcp - target) - d_end[best]),
        "rank_of_closest": rank_closest,
        "best": best,
        "grip_close_frac_nominal": float((chunks[0, off : off + n, grip_row] < 0).mean()),
        "grip_close_frac_best": float((chunks[best, off : off + n, grip_row] < 0).mean()),
        "cands_closing_frac": float((chunks[:, off : off + n, grip_row] < 0).any(1).mean()),
    }


def run_episode(policy, task, env, seed, k, execute, log):
    meta = policy.metadata
    off, n = meta.action_offset, meta.n_action_steps
    u = env.unwrapped
    cal, cmd = FetchPathDecoder(), FetchPathDecoder(COMMANDED)
    g = torch.Generator().manual_seed(seed)
    obs, _ = env.reset(seed=seed, options={"reconfigure": True})
    hist = collections.deque([obs] * meta.n_obs_steps, maxlen=meta.n_obs_steps)
    rows, done, success, grasped = [], False, False, False
    while not done:
        chunks = _np(policy.sample(torch.stack(list(hist), dim=1), k, generator=g)[0]).astype(np.float64)
        state = task.state(u, 0)
        target, want, phase = task.oracle(state)
        target = np.asarray(target, np.float64)
        qpos = _np(u.agent.robot.get_qpos()[0]).astype(np.float64)
        root = _np(u.agent.robot.pose.raw_pose[0]).astype(np.float64)
        paths = cal(chunks[:, off:], None, qpos, root)
        paths_cmd = cmd(chunks[:, off:], None, qpos, root)
        row = replan_numbers(chunks, paths, state, target, want, phase, off, n)
        d = np.asarray(state["cube"])[:2] - np.asarray(state["base_xy"])
        row["base_cube_m"] = float(np.linalg.norm(d))
        row["base_heading_err_rad"] = float((np.arctan2(d[1], d[0]) - state["base_yaw"] + np.pi) % (2 * np.pi) - np.pi)
        pick = row["best"] if execute == "ceiling" else 0
        sim = []
        for a in chunks[pick, off : off + n]:
            obs, _, term, trunc, info = env.step(torch.as_tensor(a, dtype=torch.float32)[None])
            hist.append(obs)
            sim.append(_np(u.agent.tcp.pose.p[0]).astype(np.float64))
            grasped |= bool(_np(u.agent.is_grasping(u.cube))[0])
            success |= bool(_np(info["success"])[0])
            if bool(term.any()) or bool(trunc.any()):
                done = True
                break
        sim = np.stack(sim)
        m = len(sim)
        row["decoder_err_m"] = float(np.linalg.norm(paths[pick, 1 : m + 1] - sim, axis=-1).max())
        row["decoder_err_cmd_m"] = float(np.linalg.norm(paths_cmd[pick, 1 : m + 1] - sim, axis=-1).max())
        row["sim_progress_m"] = float(np.linalg.norm(state["tcp"] - target) - np.linalg.norm(sim[-1] - target))
        rows.append(row)
        if log:
            print(
                f"  {seed} r{len(rows) - 1:02d} {phase:14s} tgt {row['tcp_target_m'] * 100:5.1f} xy "
                f"{row['tcp_cube_xy_m'] * 100:4.1f} dz {row['tcp_above_cube_m'] * 100:5.1f} open "
                f"{int(row['gripper_open'])} | spread {row['spread_m'] * 100:4.1f} end nom/best/min "
                f"{row['end_nominal_m'] * 100:4.1f}/{row['end_best_m'] * 100:4.1f}/{row['end_min_m'] * 100:4.1f}"
                f" xymin {row['xy_end_min_m'] * 100:4.1f} rank {row['rank_of_closest']:2d} | dec err "
                f"{row['decoder_err_m'] * 100:4.1f} (cmd {row['decoder_err_cmd_m'] * 100:4.1f}) sim prog "
                f"{row['sim_progress_m'] * 100:5.1f} | base {row['base_cube_m']:.2f} m "
                f"{row['base_heading_err_rad']:+.2f} rad close n/b {row['grip_close_frac_nominal']:.2f}/"
                f"{row['grip_close_frac_best']:.2f} K closing {row['cands_closing_frac']:.2f}",
                flush=True,
            )
    return {"seed": seed, "execute": execute, "success": success, "grasped": grasped, "replans": rows}


def summarise(ep):
    pre = [r for r in ep["replans"] if r["phase"] == "pre-grasp"]
    med = lambda key: float(np.median([r[key] for r in pre])) if pre else float("nan")  # noqa: E731
    return (
        f"seed {ep['seed']} ({ep['execute']}): success {int(ep['success'])} grasped {int(ep['grasped'])}; "
        f"pre-grasp {len(pre)}/{len(ep['replans'])} replans, medians: spread {med('spread_m') * 100:.1f} cm, "
        f"end nominal/best/min {med('end_nominal_m') * 100:.1f}/{med('end_best_m') * 100:.1f}/"
        f"{med('end_min_m') * 100:.1f} cm, TCP-cube xy {med('tcp_cube_xy_m') * 100:.1f} cm, "
        f"min candidate end xy {med('xy_end_min_m') * 100:.1f} cm, decoder err {med('decoder_err_m') * 100:.1f} "
        f"cm (cmd {med('decoder_err_cmd_m') * 100:.1f}), rank of closest {med('rank_of_closest'):.0f}; "
        f"first close: {_first_close(ep)}"
    )


def _first_close(ep):
    """The first replan at which at least half of the K candidates close the gripper: where, and how many."""
    reps = ep["replans"]
    for i, r in enumerate(reps):
        if r.get("cands_closing_frac", 0.0) >= 0.5:
            before = reps[i - 1]["cands_closing_frac"] * 100 if i else float("nan")
            return (
                f"replan {i} ({r['phase']}), TCP-cube xy {r['tcp_cube_xy_m'] * 100:.1f} cm, "
                f"{r['tcp_above_cube_m'] * 100:.1f} cm above it, {r['cands_closing_frac'] * 100:.0f}% of K close "
                f"(the replan before: {before:.0f}%)"
            )
    return "never"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="FetchPick-v1@qpos1.0")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1005, 1019])
    ap.add_argument("--k", type=int, default=40)
    ap.add_argument("--execute", choices=("nominal", "ceiling"), default="nominal")
    ap.add_argument("--quiet", action="store_true", help="no per-replan lines")
    ap.add_argument("--json", default=None)
    ap.add_argument("--from-json", default=None, help="print the summaries of a --json file and exit")
    args = ap.parse_args()
    if args.from_json:
        with open(args.from_json) as f:
            for ep in json.load(f):
                print(summarise(ep))
        return
    torch.set_num_threads(1)
    env_id = args.task.partition("@")[0]
    policy = load_policy(f"eve_gym/checkpoints/{env_id}-flow")
    task, env = make_task_env(args.task, policy.metadata.control_mode, render_mode=None)
    eps = []
    for seed in args.seeds:
        eps.append(run_episode(policy, task, env, seed, args.k, args.execute, not args.quiet))
        print(summarise(eps[-1]), flush=True)
    env.close()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(eps, f)


if __name__ == "__main__":
    main()
