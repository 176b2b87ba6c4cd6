"""Probe (issue 37): what the oracle Primitive's nudges do on PutCubeOnPlatePixels-v1 with the pixel flow policy.

Runs the ``ensemble`` arm (Pivot + Primitive every other replan, answers held one replan, oracle verifiers)
as ``eve-eval`` builds it (``eve_gym.eval.build.build``), and logs, per replan: the TCP, the oracle's waypoint
and phase, the Primitive's answer (its world displacement, every option's cost), the fingers, and the TCP after
the chunk was executed. Prints one line per replan and a summary per episode; ``--json`` writes the rows.

    PYTHONPATH=$PWD nice -n 15 python research/pixel_primitive_probe.py --seeds 1000 1001 --arm ensemble

Columns: ``err`` = |TCP - waypoint| (m); ``lat_cam`` / ``lat_base`` = the waypoint-minus-TCP component along the
camera's image-right axis (flattened) / the base (= world) y axis; ``disp`` = the nudge's world displacement;
``moved`` = the TCP's displacement over the replan; ``along`` = its component along the nudge direction.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from eve_gym.eval.build import build
from eve_gym.verifiers import oracle as oracle_mod
from eve_gym.verifiers.primitive import camera_horizontal_axes, primitive_displacement
from eve_gym.wrappers import nominal_chunk

ASKS: list[dict] = []
_orig = oracle_mod.OracleVerifier._primitive


def _logged(self, inp, target, want):
    out = _orig(self, inp, target, want)
    extr = inp.camera_params[self.camera]["extrinsic_cv"]
    none_pos = None  # the oracle's own "none" (the nominal chunk's decoded end with primitive_baseline="nominal")
    if getattr(self, "primitive_baseline", "stay") == "nominal" and inp.paths is not None:
        nominal = np.asarray(inp.paths[0], np.float64)
        none_pos = nominal[min(int(inp.meta.get("n_action_steps", len(nominal) - 1)), len(nominal) - 1)]
    costs = oracle_mod.primitive_costs(
        inp.tcp_pose[:3], extr, np.asarray(target), want, inp.state.get("gripper_open"), self.magnitude_m, none_pos
    )
    label = None if out.abstained else out.choice_label
    disp = None if label is None else primitive_displacement(label, extr, self.magnitude_m)[0].tolist()
    right, fwd = camera_horizontal_axes(extr)
    ASKS.append(
        {
            "label": label,
            "disp": disp,
            "costs": costs,
            "right": right.tolist(),
            "forward": fwd.tolist(),
            "want": want,
            "gripper_open": inp.state.get("gripper_open"),
            "ref": None if out.abstained else np.asarray(out.trajectory).tolist(),
        }
    )
    return out


oracle_mod.OracleVerifier._primitive = _logged


def build_stack(arm: str, policy: str, scale: float, steps: int):
    """The stack ``eve-eval`` runs for ``arm``, with the policy's guided sampler wrapped to log its chunks."""
    kw = {"guidance_scale": scale} if arm != "base" else {}
    st = build("PutCubeOnPlatePixels-v1", arm, policy, "oracle", max_episode_steps=steps, **kw)
    st.guided = []
    orig_guided = st.policy.guided_sample

    def logged_guided(obs_history, reference, **kw):
        out = orig_guided(obs_history, reference, **kw)
        m = kw.get("mask")
        st.guided.append(
            {
                "reference": reference[0].tolist(),
                "mask": None if m is None else m[0].tolist(),
                "actions": out.actions[0].tolist(),
            }
        )
        return out

    st.policy.guided_sample = logged_guided
    return st


def run(st, seed: int) -> list[dict]:
    """One episode of seed ``seed`` on the built stack; one row per replan."""
    env, task, guided = st.env, st.task, st.guided
    u = env.unwrapped
    rows = []
    ASKS.clear()
    obs, info = env.reset(seed=seed, options={"reconfigure": True})
    replan, mark = 0, 0
    while True:
        fresh, mark = ASKS[mark:], len(ASKS)  # asked after the last step: this chunk's answer
        s = task.state(u, 0)
        target, want, phase = task.oracle(s)
        nominal = nominal_chunk(info)[0].numpy()
        g0 = len(guided)
        obs, _, term, trunc, info = env.step(nominal_chunk(info))
        s2 = task.state(u, 0)
        inc = info["eve"].get("incorporation", {})
        rows.append(
            {
                "seed": seed,
                "replan": replan,
                "ask": fresh[-1] if fresh else None,
                "phase": phase,
                "tcp": s["tcp"].tolist(),
                "target": np.asarray(target).tolist(),
                "obj": s["obj"].tolist(),
                "tcp_after": s2["tcp"].tolist(),
                "gripper_open": s["gripper_open"],
                "gripper_open_after": s2["gripper_open"],
                "finger": float(u.agent.robot.get_qpos()[0, -1]),
                "nominal": nominal.tolist(),
                "guided": guided[-1] if len(guided) > g0 else None,
                "applied": bool(inc["applied"][0]) if inc else False,
                "held": bool(inc["held"][0]) if inc else False,
                "grasped": s2["is_grasped"],
                "success": bool(torch.as_tensor(info.get("success", 0)).any()),
            }
        )
        replan += 1
        if bool(torch.as_tensor(term).any() or torch.as_tensor(trunc).any()):
            break
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000])
    ap.add_argument("--arm", default="ensemble")
    ap.add_argument("--policy", default="PutCubeOnPlate-v1-pixel-flow")
    ap.add_argument("--guidance-scale", type=float, default=7.5)
    ap.add_argument("--max-episode-steps", type=int, default=80)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    allrows = []
    st = build_stack(args.arm, args.policy, args.guidance_scale, args.max_episode_steps)
    for seed in args.seeds:
        rows = run(st, seed)
        for r in rows:
            tcp, tgt, after = (np.array(r[k]) for k in ("tcp", "target", "tcp_after"))
            a = r["ask"]
            right = np.array(a["right"]) if a else np.array([0.0, 1.0, 0.0])
            moved = after - tcp
            line = (
                f"seed {seed} r{r['replan']:2d} {r['phase']:9s} err {np.linalg.norm(tgt - tcp):.3f} "
                f"lat_cam {np.dot(tgt - tcp, right):+.3f} lat_base {tgt[1] - tcp[1]:+.3f} "
                f"dz {tgt[2] - tcp[2]:+.3f} fing {r['finger']:.3f} "
                f"moved [{moved[0]:+.3f} {moved[1]:+.3f} {moved[2]:+.3f}]"
            )
            if a and a["label"]:
                d = np.array(a["disp"]) if a["disp"] is not None else np.zeros(3)
                nd = np.linalg.norm(d)
                along = float(np.dot(moved, d) / nd) if nd > 0 else float("nan")
                line += f"  ASK {a['label']:13s} along {along:+.3f} err_after {np.linalg.norm(tgt - after):.3f}"
            elif a:
                line += "  ASK none"
            if r["grasped"]:
                line += " GRASPED"
            print(line)
        print(f"seed {seed}: success {any(r['success'] for r in rows)}, {len(rows)} replans")
        allrows += rows
    st.close()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(allrows, f)


if __name__ == "__main__":
    main()
