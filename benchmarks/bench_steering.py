"""Steering overhead per replan by stage (VLM wait excluded), ensemble latency over its slowest
verifier, and the peak memory of one steered env (real PickCube-v1, shipped diffusion policy, K = 40).

Figure 2: the steered stack (Pivot + Primitive through the real VLM client, verified at every
replan, guided re-denoising) runs ``--replans`` replans against a loopback server that answers at
once; each stage is timed on the same inputs: sampling (K candidates, one batched call), MMD
(STAC), rendering the verifier camera, decoding the K paths, projection and drawing of the Pivot
overlay, encoding the images sent (resize + PNG), guided re-denoising, and the env steps of one
chunk. The nominal replan is the frozen policy alone: one sample and the same env steps.

Figure 3: the same stack against a server of fixed latency L, with both verifiers and with each
alone; the ensemble's verify time over the slower single verifier's.

    python benchmarks/bench_steering.py [--replans 6] [--latency 2.0] [--json out.json]
"""
from __future__ import annotations

import argparse
import time

import torch
from _common import LimitedVLMServer, build_stack, machine, median, peak_rss_mb, rss_mb, write_json

from eve_gym.ops.mmd import stac_score
from eve_gym.ops.selection import select_diverse
from eve_gym.verifiers.client import encode_image, resize_for_vlm
from eve_gym.verifiers.inputs import make_context_fn
from eve_gym.verifiers.pivot import project_points, render_pivot_image
from eve_gym.wrappers import nominal_chunk


def _t(fn, repeats: int = 3) -> tuple[float, float]:
    """Median (wall, CPU) seconds of ``fn()`` after one warm-up call; CPU is this process's, all threads
    (lavapipe renders on its own threads), so it does not grow with the load other jobs put on the machine."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return median(wall), median(cpu)


def _run(env, replans: int, seed: int = 0) -> list[dict]:
    """Per-replan timings of the stack (info["eve"]["timing"]), the first replan dropped (warm-up)."""
    _, info = env.reset(seed=seed)
    rows = []
    for _ in range(replans + 1):
        _, _, term, trunc, info = env.step(nominal_chunk(info))
        rows.append(dict(info["eve"]["timing"]))
        if bool(torch.as_tensor(term).any() or torch.as_tensor(trunc).any()):
            _, info = env.reset(seed=seed + 1)
    return rows[1:]


def stages(replans: int) -> dict:
    from eve_gym.robots.panda import EE_DELTA_POS_GAIN
    from eve_gym.robots.path_decoder import make_path_decoder

    rss0 = rss_mb()
    with LimitedVLMServer(latency_s=0.0, concurrency=64) as server:
        env, policy, task = build_stack(verifiers="ensemble", base_urls=[server.base_url])
        rows = _run(env, replans)  # the real stack end to end (also warms every stage up)
        rss_one = rss_mb()
        meta, un = policy.metadata, env.unwrapped
        k = env.get_wrapper_attr("num_candidates")
        _, info = env.reset(seed=0)
        _, _, _, _, info = env.step(nominal_chunk(info))
        hist = env.get_wrapper_attr("obs_history")
        g = torch.Generator().manual_seed(0)
        prev, curr = policy.sample(hist, k, generator=g).float(), policy.sample(hist, k, generator=g).float()
        dims = [i for i in range(meta.action_dim) if i != meta.gripper_index % meta.action_dim]
        inp = make_context_fn(policy, task)(un, 0, info)
        idx = select_diverse(inp.candidates, 5)
        cam = inp.camera_params[task.camera]
        pts = inp.paths[idx].reshape(-1, 3)
        image = render_pivot_image(inp, idx, camera=task.camera)
        raw = inp.images[task.camera]
        qpos, base = un.agent.robot.get_qpos()[0].numpy(), un.agent.robot.pose.raw_pose[0].numpy()
        decoder = make_path_decoder(meta.control_mode, gain=EE_DELTA_POS_GAIN)
        future = inp.candidates[:, meta.action_offset:]
        ref = torch.as_tensor(inp.candidates[3])[None]
        mask = torch.ones_like(ref, dtype=torch.bool)
        chunk = nominal_chunk(info)[0, meta.action_offset:meta.action_offset + meta.n_action_steps]
        state = un.get_state_dict()

        def env_steps():
            un.set_state_dict(state)
            for row in chunk:
                un.step(row[None])

        st = {
            "sampling_K": _t(lambda: policy.sample(hist, k, generator=g)),
            "mmd": _t(lambda: stac_score(prev, curr, meta.n_action_steps, action_dims=dims)),
            "render": _t(lambda: un.get_sensor_images()),
            "decoding": _t(lambda: decoder(future, inp.tcp_pose, qpos, base)),
            "selection": _t(lambda: select_diverse(inp.candidates, 5)),
            "projection": _t(lambda: project_points(pts, cam["intrinsic_cv"], cam["extrinsic_cv"])),
            "drawing": _t(lambda: render_pivot_image(inp, idx, camera=task.camera)),
            "encoding": _t(lambda: [encode_image(resize_for_vlm(im, 448)) for im in (image, raw)]),
            "guided_redenoising": _t(lambda: policy.guided_sample(hist, ref, guidance_scale=2.0, guidance_steps=6,
                                                                  mask=mask, generator=g)),
            "env_steps": _t(env_steps),
        }
        # drawing is timed with its projection: keep only the drawing
        st["drawing"] = tuple(max(0.0, d - p) for d, p in zip(st["drawing"], st["projection"]))
        nominal_sample = _t(lambda: policy.sample(hist, 1, generator=g))
        env.close()
    out = {"num_candidates": k, "replans": replans, "stages": {}, "stack_timing_s": {
        key: median(r[key] for r in rows) for key in ("sample_s", "stac_s", "verify_s", "incorporate_s", "env_s")}}
    for j, unit in enumerate(("wall", "cpu")):
        st_u = {name: v[j] for name, v in st.items()}
        steered = sum(st_u.values())
        nominal = nominal_sample[j] + st_u["env_steps"]
        monitored = st_u["sampling_K"] + st_u["mmd"] + st_u["env_steps"]
        out["stages"][unit] = {"stages_s": st_u, "nominal_sample_s": nominal_sample[j], "nominal_replan_s": nominal,
                               "monitored_replan_s": monitored, "steered_replan_s": steered,
                               "ratio_vs_nominal": steered / nominal, "ratio_vs_monitored": steered / monitored}
    out.update(rss_before_mb=rss0, rss_one_steered_env_mb=rss_one, peak_rss_mb=peak_rss_mb())
    return out


def ensemble(latency: float, replans: int) -> dict:
    out = {"latency_s": latency}
    with LimitedVLMServer(latency_s=latency, concurrency=64) as server:
        policy = None
        for which in ("pivot", "primitive", "ensemble"):
            env, policy, _ = build_stack(verifiers=which, base_urls=[server.base_url], policy=policy)
            out[f"{which}_verify_s"] = median(r["verify_s"] for r in _run(env, replans))
            env.close()
    slowest = max(out["pivot_verify_s"], out["primitive_verify_s"])
    out["ratio_vs_slowest"] = out["ensemble_verify_s"] / slowest
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--replans", type=int, default=6)
    p.add_argument("--latency", type=float, default=2.0, help="server latency of figure 3, seconds")
    p.add_argument("--json", default=None)
    a = p.parse_args()
    torch.set_num_threads(1)
    m = machine()
    print(f"machine: {m}")
    s = stages(a.replans)
    print(f"\nfigure 2: one replan of PickCube-v1, K={s['num_candidates']}, each stage median of 3 (ms)")
    w, c = s["stages"]["wall"], s["stages"]["cpu"]
    print(f"  {'stage':<20} {'wall':>8} {'cpu':>8}")
    for name in w["stages_s"]:
        print(f"  {name:<20} {w['stages_s'][name] * 1e3:8.1f} {c['stages_s'][name] * 1e3:8.1f}")
    for unit, r in s["stages"].items():
        print(f"  [{unit}] steered replan {r['steered_replan_s'] * 1e3:.0f} ms (VLM wait excluded) | nominal "
              f"(1 sample + env) {r['nominal_replan_s'] * 1e3:.0f} ms -> {r['ratio_vs_nominal']:.2f}x | monitored "
              f"base arm (K samples + MMD + env) {r['monitored_replan_s'] * 1e3:.0f} ms -> "
              f"{r['ratio_vs_monitored']:.2f}x")
    print(f"  the stack itself, median per replan (wall s): {s['stack_timing_s']}")
    print(f"figure 6: RSS with one steered env {s['rss_one_steered_env_mb']:.0f} MB "
          f"(before building it {s['rss_before_mb']:.0f} MB), peak {s['peak_rss_mb']:.0f} MB")
    e = ensemble(a.latency, a.replans)
    print(f"\nfigure 3: verify time per replan against a server of latency {a.latency:.2f} s: pivot "
          f"{e['pivot_verify_s']:.3f} s, primitive {e['primitive_verify_s']:.3f} s, ensemble "
          f"{e['ensemble_verify_s']:.3f} s -> {e['ratio_vs_slowest']:.2f}x its slowest verifier")
    write_json(a.json, {"machine": m, "steering": s, "ensemble": e})


if __name__ == "__main__":
    main()
