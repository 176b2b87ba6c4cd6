"""How far apart are a policy's K candidates, and how much better is the best of them than the nominal?

Rolls out the base arm (no verifier) of each *driver* policy on a (shifted) task and, at every
replan, samples K candidates from *every* listed policy on that same observation history, so the
diffusion and flow policies are compared on identical states. Per replan and policy it records:

* ``exec_l2``: mean pairwise L2 distance of the executed rows (the n_action_steps rows the env would
  run, flattened, env action units);
* ``end_m``: mean pairwise distance (metres) of the decoded TCP positions after the executed rows;
* ``grip_split``: fraction of candidates whose mean gripper command on the executed rows has the
  other sign than the nominal's;
* ``cost_nominal`` / ``cost_best``: the oracle-pivot cost (``eve_gym.verifiers.oracle.pivot_costs``,
  metres) of candidate 0 and of the best of all K: the room best-of-K selection has at that state.

* with ``--guidance-scales``: ``guided_w<w>``, the RMS distance of a guided re-sample (the policy's
  own ``guided_sample``, last ``--guidance-steps`` steps, fresh noise shared by every scale) to the
  reference z = the oracle's best of the K candidates (what the ceiling would pick), divided by
  that distance at scale 0: 1 = guidance did nothing, 0 = the sample landed on z.

It prints the means by policy and by oracle phase and writes every replan's row to ``--out``.

    .venv/bin/python research/candidate_spread.py --task PickCube-v1@qpos0.2 --episodes 5 \
        --policies PickCube-v1-diffusion PickCube-v1-flow --num-candidates 40 --seed 1000 \
        --out outputs/spread/qpos0.2.json

A policy spec ``NAME:key=value,key=value`` measures that policy with stochastic sampling options
(``GenerativeChunkPolicy.set_sampling``), e.g. ``PickCube-v1-flow:temperature=1.5`` or
``PickCube-v1-flow:mix=0.5,mix_steps=3``; the drivers (plain names) always roll out as shipped.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch


def pairwise_mean(x: np.ndarray) -> float:
    """Mean L2 distance over the K(K-1)/2 pairs of the rows of ``x`` (K, D)."""
    k = len(x)
    if k < 2:
        return 0.0
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    return float(d[np.triu_indices(k, 1)].mean())


def guided_ratios(policy, hist, reference: np.ndarray, scales, steps, generator) -> dict:
    """``guided_w<w>``: distance of a guided re-sample to ``reference`` (H, A) over the unguided one's."""
    from eve_gym.ops.incorporation import masked_rms

    z = torch.as_tensor(reference, dtype=torch.float32)[None]
    m = policy.metadata
    noise = torch.randn((1, m.chunk_size, m.action_dim), generator=generator)
    base = policy.guided_sample(hist, z, guidance_scale=0.0, guidance_steps=steps, noise=noise)
    d0 = float(masked_rms(base.actions, z)[0])
    out = {"guided_d0": d0}
    for w in scales:
        g = policy.guided_sample(hist, z, guidance_scale=float(w), guidance_steps=steps, noise=noise)
        out[f"guided_w{w:g}"] = float(masked_rms(g.actions, z)[0]) / max(d0, 1e-9)
    return out


def spread_row(chunks: np.ndarray, meta, decoder, tcp_pose, qpos, base_pose, target, want, phase, state) -> dict:
    """The spread and best-of-K numbers of one candidate set ``chunks`` (K, H, A)."""
    from eve_gym.verifiers.oracle import pivot_costs

    off, n = meta.action_offset, meta.n_action_steps
    executed = chunks[:, off:off + n]
    paths = np.asarray(decoder(chunks[:, off:], tcp_pose, qpos, base_pose), dtype=np.float64)
    ends = paths[:, n]
    row = {"exec_l2": pairwise_mean(executed.reshape(len(chunks), -1)), "end_m": pairwise_mean(ends)}
    gi = meta.gripper_index
    grips = None
    if gi is not None:
        g = executed[..., gi].mean(1)
        row["grip_split"] = float((np.sign(g[1:]) != np.sign(g[0])).mean()) if len(g) > 1 else 0.0
        grips = chunks[:, off:, gi]
    costs = pivot_costs(paths, grips, np.asarray(target), want, phase, state)
    row["cost_nominal"], row["cost_best"] = float(costs[0]), float(costs.min())
    row["best"] = int(np.argmin(costs))
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="PickCube-v1@qpos0.2")
    ap.add_argument("--policies", nargs="+", default=["PickCube-v1-diffusion", "PickCube-v1-flow"])
    ap.add_argument("--drivers", nargs="*", default=None, help="policies whose base rollouts give the states "
                    "(default: all of --policies)")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--num-candidates", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--max-replans", type=int, default=0, help="stop each episode after this many replans (0 = no cap)")
    ap.add_argument("--guidance-scales", type=float, nargs="*", default=[])
    ap.add_argument("--guidance-steps", type=int, default=6, help="guided steps (the arms' default: 6)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    import eve_gym.tasks.adapters  # noqa: F401  (registers the envs)
    from eve_gym.policies.factory import load_policy
    from eve_gym.robots.panda import EE_DELTA_POS_GAIN
    from eve_gym.robots.path_decoder import make_path_decoder
    from eve_gym.stack import make_steered
    from eve_gym.tasks.adapters import make_task_env
    from eve_gym.wrappers import nominal_chunk

    samplers, options = {}, {}
    for spec in args.policies:
        name, _, opts = spec.partition(":")
        p = load_policy(name)
        try:
            options[spec] = {k: float(v) for k, v in (kv.split("=", 1) for kv in opts.split(",") if kv)}
            p.set_sampling(**options[spec])
        except ValueError as e:
            ap.error(f"--policies {spec!r}: {e} (expected NAME or NAME:key=value,key=value)")
        samplers[spec] = p
    drivers = args.drivers if args.drivers is not None else sorted({s.partition(":")[0] for s in args.policies})
    # the drivers roll out with the shipped sampler, whatever options the measured samplers have
    policies = {name: load_policy(name) for name in drivers}
    metas = {n: p.metadata for n, p in {**policies, **samplers}.items()}
    if len({(m.control_mode, m.chunk_size, m.action_offset, m.n_action_steps) for m in metas.values()}) != 1:
        ap.error("--policies must share control mode, chunk size and executed rows")
    meta = next(iter(metas.values()))
    decoder = make_path_decoder(meta.control_mode, gain=EE_DELTA_POS_GAIN)

    rows, outcomes = [], []
    t0 = time.perf_counter()
    for driver in drivers:
        task, env = make_task_env(args.task, meta.control_mode)
        env = make_steered(env, policies[driver], task=task, num_candidates=1, triggers=("never",),
                           seed=args.seed)
        for ep in range(args.episodes):
            seed = args.seed + ep
            # variants of one policy share their noise (common random numbers): seeded by the base name
            bases = sorted({sp.partition(":")[0] for sp in args.policies})
            gens = {sp: torch.Generator().manual_seed(seed * 7 + bases.index(sp.partition(":")[0]))
                    for sp in args.policies}
            obs, info = env.reset(seed=seed, options={"reconfigure": True})
            replan, done = 0, False
            while not done:
                u = env.unwrapped
                hist = env.get_wrapper_attr("obs_history")
                state = task.state(u, 0)
                target, want, phase = task.oracle(state)
                tcp_pose = u.agent.tcp.pose.raw_pose[0].cpu().numpy().astype(np.float64)
                qpos = u.agent.robot.get_qpos()[0].cpu().numpy().astype(np.float64)
                base_pose = u.agent.robot.pose.raw_pose[0].cpu().numpy().astype(np.float64)
                for name, p in samplers.items():
                    chunks = p.sample(hist, args.num_candidates, generator=gens[name])[0].numpy()
                    r = spread_row(chunks, meta, decoder, tcp_pose, qpos, base_pose, target, want, phase, state)
                    if args.guidance_scales:
                        r.update(guided_ratios(p, hist, chunks[r["best"]], args.guidance_scales,
                                               args.guidance_steps, gens[name]))
                    rows.append({"driver": driver, "policy": name, "episode": ep, "replan": replan,
                                 "phase": phase, **r})
                obs, _, term, trunc, info = env.step(nominal_chunk(info))
                replan += 1
                done = bool(torch.as_tensor(term).any() or torch.as_tensor(trunc).any()) or \
                    (args.max_replans > 0 and replan >= args.max_replans)
            ep_info = info["eve"]["episode"]
            outcomes.append({"driver": driver, "episode": ep, "seed": seed,
                             "success_once": bool(ep_info["success_once"][0]), "replans": replan})
            print(f"[{time.perf_counter() - t0:6.0f} s] driver {driver} episode {ep} seed {seed}: "
                  f"success {outcomes[-1]['success_once']}, {replan} replans", file=sys.stderr)
        env.close()

    keys = ["exec_l2", "end_m", "grip_split", "cost_nominal", "cost_best"]
    keys += [f"guided_w{w:g}" for w in args.guidance_scales]
    summary: dict = {}
    print(f"{args.task}, K = {args.num_candidates}, {args.episodes} episodes per driver, seeds "
          f"{args.seed}..{args.seed + args.episodes - 1}, drivers {drivers}")
    print(f"{'policy':34s} {'phase':10s} {'n':>4s} " + " ".join(f"{k:>12s}" for k in keys) + f" {'gap':>8s}")
    print("(exec_l2: executed rows, action units; end_m, cost_*, gap: metres; guided_w*: distance to z "
          "over the unguided one)")
    groups = defaultdict(list)
    for r in rows:
        groups[(r["policy"], "all")].append(r)
        groups[(r["policy"], r["phase"])].append(r)
    for (name, phase), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1] != "all", kv[0][1])):
        means = {k: float(np.mean([r[k] for r in rs if k in r])) for k in keys}
        means["gap"] = means["cost_nominal"] - means["cost_best"]
        summary.setdefault(name, {})[phase] = {"n": len(rs), **means}
        print(f"{name:34s} {phase:10s} {len(rs):4d} " + " ".join(f"{means[k]:12.4f}" for k in keys)
              + f" {means['gap']:8.4f}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"args": vars(args), "sampling": options, "summary": summary,
                                              "outcomes": outcomes, "rows": rows}, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
