"""Runs the episodes of an evaluation: builds each arm's stack, steps it, turns info into records."""
from __future__ import annotations

import logging
import math
import time
import traceback
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from eve_gym.eval.build import arm_guidance_scale, build_arm
from eve_gym.eval.config import ArmConfig, EvalConfig
from eve_gym.policies.factory import default_checkpoint, load_policy
from eve_gym.runs import DiskFull, is_disk_full, make_record, write_file_atomic
from eve_gym.tasks.registry import get_task
from eve_gym.wrappers import nominal_chunk
from eve_gym.wrappers.verifier_ensemble import intervention_log

__all__ = ["ArmRuntime", "resolve_guidance_scales", "run_batch", "run_episode"]

logger = logging.getLogger(__name__)


def resolve_guidance_scales(cfg: EvalConfig) -> dict[str, dict[str, dict[str, Any]]]:
    """``{task: {arm: {"scale", "source"}}}`` for every steered arm of ``cfg``: what its manifest records.

    Loads each policy an arm without its own scale needs, once (a server: one connection, closed after); a
    policy that does not load is recorded as ``{"scale": None, "source": "unresolved: <error>"}`` (its episodes
    record the error itself).
    """
    out: dict[str, dict[str, dict[str, Any]]] = {}
    policies: dict[str, Any] = {}
    try:
        for task in cfg.tasks:
            rows = out.setdefault(task, {})
            for arm in (a for a in cfg.arms if a.verifiers):
                try:
                    policy = None
                    if arm.guidance_scale is None:
                        name = cfg.policy or default_checkpoint(get_task(task)[0].env_id)
                        policy = policies[name] if name in policies else policies.setdefault(name, load_policy(name))
                    scale, source = arm_guidance_scale(arm, policy)
                    rows[arm.name] = {"scale": scale, "source": source}
                except Exception as e:  # noqa: BLE001 - provenance only: the episodes report what broke
                    msg = str(e).splitlines()[0] if str(e) else type(e).__name__
                    rows[arm.name] = {"scale": None, "source": f"unresolved: {msg}"}
    finally:
        for p in policies.values():
            close = getattr(p, "close", None)
            if callable(close):
                close()
    return out


class ArmRuntime:
    """An env + policy + stack for one (task, arm), reused across episodes in a worker (built by
    :func:`eve_gym.eval.build.build_arm`, the one place that assembles a stack)."""

    def __init__(self, task_name: str, arm: ArmConfig, cfg: EvalConfig, out_dir: str | None) -> None:
        built = build_arm(task_name, arm, cfg, out_dir=out_dir)
        self.policy, self.task, self.env, self.num_envs, self.device = (built.policy, built.task, built.env,
                                                                        built.num_envs, built.device)
        self.threshold, self.threshold_source = built.threshold, built.threshold_source
        self.guidance_scale, self.guidance_source = built.guidance_scale, built.guidance_source
        self.arm, self.task_name, self.cfg, self.audit = arm, task_name, cfg, built.audit

    def close(self) -> None:
        self.env.close()


def _f(x, b: int = 0) -> float:
    return float(torch.as_tensor(x).reshape(-1)[b])


def run_episode(rt: ArmRuntime, episode_id: int, *, video_path: str | None = None) -> dict[str, Any]:
    """Runs one episode of ``rt``'s arm with seed ``cfg.seed + episode_id``; never raises."""

    seed = rt.cfg.seed + episode_id
    if getattr(rt, "audit", None) is not None:  # every verifier call of this episode names it
        rt.audit.context = {"episode_id": episode_id, "seed": seed}
    lat = {"sample_s": 0.0, "stac_s": 0.0, "verify_s": 0.0, "incorporate_s": 0.0, "env_s": 0.0, "total_s": 0.0}
    t0 = time.perf_counter()
    frames: list[np.ndarray] = []
    try:
        opts = {"reconfigure": True} if rt.cfg.reconfigure else None
        obs, info = rt.env.reset(seed=seed, options=opts)
        _add_timing(lat, info)
        interventions = 0
        while True:
            if video_path is not None and hasattr(rt.env.unwrapped, "get_sensor_images"):  # no camera: no video
                frames.append(_frame(rt, info))
            obs, _, term, trunc, info = rt.env.step(nominal_chunk(info))
            _add_timing(lat, info)
            eve = info["eve"]
            if "incorporation" in eve:
                interventions = int(eve["incorporation"]["num_interventions"][0])
            if bool(torch.as_tensor(term).any() or torch.as_tensor(trunc).any()):
                break
        lat["total_s"] = time.perf_counter() - t0
        rec = _episode_record(rt, info, 0, episode_id, seed, lat, time.perf_counter() - t0, interventions)
    except Exception as e:  # noqa: BLE001 - an env or verifier failure must not end the evaluation
        if isinstance(e, DiskFull) or is_disk_full(e):  # a full disk (an audit file) stops the run, unrecorded
            raise e if isinstance(e, DiskFull) else DiskFull(f"no space left on the device writing the outputs "
                                                             f"of episode {episode_id} ({e})") from None
        lat["total_s"] = time.perf_counter() - t0
        logger.error("episode %s/%s/%d failed: %s", rt.task_name, rt.arm.name, episode_id, e)
        rec = make_record(arm=rt.arm.name, task=rt.task_name, episode_id=episode_id, seed=seed,
                          error=f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=5)}",
                          wall_s=time.perf_counter() - t0, latency=lat)
        rt.broken = True
    if video_path is not None and frames:
        _write_video(frames, video_path)
    return rec


def _episode_record(rt: ArmRuntime, info: dict, b: int, episode_id: int, seed: int, lat: dict, wall_s: float,
                    interventions: int) -> dict[str, Any]:
    """The record of the episode that env row ``b`` just ended (its last ``info``)."""

    eve = info["eve"]
    ep, st = eve["episode"], eve["stac"]
    v = eve.get("verifiers")
    inc = eve.get("incorporation")
    return make_record(
        arm=rt.arm.name, task=rt.task_name, episode_id=episode_id, seed=seed,
        success_once=bool(ep["success_once"][b]), success_at_end=bool(ep["success_at_end"][b]),
        length=int(ep["episode_len"][b]), **{"return": _f(ep["return"], b)}, subtask=rt.task.subtask,
        failure_label=(ep.get("labels") or [None] * (b + 1))[b] or "unknown",
        events=list((ep.get("events") or [[]] * (b + 1))[b] or []),
        triggers=int(st["num_triggers"][b]), interventions=interventions,
        verifier_calls=int(v["num_calls"][b]) if v else 0, abstentions=int(v["num_abstentions"][b]) if v else 0,
        fallbacks=int(v["num_fallbacks"][b]) if v else 0, diverged=int(inc["num_diverged"][b]) if inc else 0,
        stac_max=_f(st["max_score"], b), stac_cum=_f(st["cumulative"], b), latency=lat,
        wall_s=wall_s,
        extra={"cumulative_force": _f(ep["cumulative_force"], b), "threshold": rt.threshold,
               **({"guidance_scale": rt.guidance_scale} if rt.arm.verifiers else {}),
               **({"held": int(inc["num_held"][b])} if inc is not None and rt.arm.hold else {}),
               **({"interventions": log} if (log := intervention_log(rt.env, b)) else {})})


def run_batch(rt: ArmRuntime, queue: list[int], *, videos: dict[int, str] | None = None, emit=None) -> list[dict]:
    """Runs the episodes in ``queue`` (episode ids, consumed) B at a time in ``rt``'s batched env.

    Every row starts an episode with its seed ``cfg.seed + episode_id``; when a row's episode ends,
    its record is made from that step's info (row ``b``), and the row alone is reset with the next
    episode's seed (``options["env_idx"]``) while the other rows go on. Every random stream of the
    stack is per row (:mod:`eve_gym.seeding`), and a finished row is held at its end until the
    chunk the others execute is done, so each record is the one the episode gives alone. The batch
    timings of a replan are split equally among the rows running in it.

    Returns the records (``emit(rec, b)`` instead, if given, as each episode ends: its record and the env
    row ``b`` it ran in, before the row is reset, so per-row counters can be read into it). Never raises: an env
    or verifier failure gives an error record for each episode running, sets ``rt.broken`` and stops
    (the episodes left in ``queue`` are the caller's to run on a rebuilt runtime).
    """

    out: list[dict] = []
    give = (lambda rec, _row: out.append(rec)) if emit is None else emit
    videos = videos or {}
    b_n = rt.num_envs
    rows: list[int | None] = [None] * b_n
    lats = [_blank_latency() for _ in range(b_n)]
    starts = [0.0] * b_n
    frames: dict[int, list[np.ndarray]] = {}
    cfg = rt.cfg

    def start(bs: list[int]) -> None:
        for b in bs:
            rows[b] = queue.pop(0)
            lats[b], starts[b] = _blank_latency(), time.perf_counter()
            if rows[b] in videos:
                frames[rows[b]] = []
        rt.row_context = {b: {"episode_id": rows[b], "seed": cfg.seed + rows[b]} for b in range(b_n)
                          if rows[b] is not None}

    def finish(b: int, rec: dict) -> None:
        ep = rows[b]
        rows[b] = None
        if ep in frames:
            if frames[ep]:
                _write_video(frames.pop(ep), videos[ep])
            else:
                frames.pop(ep)
        try:
            give(rec, b)
        except Exception as e:  # the caller's (e.g. RunAborted): not an env failure, passed on as is
            raise _EmitFailed() from e

    try:
        first = list(range(min(b_n, len(queue))))
        start(first)
        # rows without an episode (fewer episodes than envs) run a copy of the first one, never recorded
        seeds = [cfg.seed + (rows[b] if rows[b] is not None else rows[0]) for b in range(b_n)]
        opts = {"reconfigure": True} if cfg.reconfigure else None
        obs, info = rt.env.reset(seed=seeds if b_n > 1 else seeds[0], options=opts)  # B = 1: a plain env's int
        _share_timing(lats, rows, info)
        while any(r is not None for r in rows):
            _add_frames(rt, info, rows, frames)
            obs, _, term, trunc, info = rt.env.step(nominal_chunk(info))
            _share_timing(lats, rows, info)
            eve = info["eve"]
            done = torch.as_tensor(eve["episode"]["done"]).reshape(-1)
            ended = [b for b in range(b_n) if rows[b] is not None and bool(done[b])]
            for b in ended:
                lats[b]["total_s"] = time.perf_counter() - starts[b]
                n_int = int(eve["incorporation"]["num_interventions"][b]) if "incorporation" in eve else 0
                finish(b, _episode_record(rt, info, b, rows[b], cfg.seed + rows[b], lats[b],
                                          time.perf_counter() - starts[b], n_int))
            refill = ended[:len(queue)]
            if refill:
                start(refill)
                # ManiSkill's GPU backend rebuilds every scene at a reconfigure: a partial reset there keeps them
                part = opts if getattr(cfg, "sim_backend", "cpu") == "cpu" else None
                idx = {**(part or {}), "env_idx": torch.tensor(refill)}
                new_seeds = [cfg.seed + rows[b] for b in refill]
                obs, info = rt.env.reset(seed=new_seeds if b_n > 1 else new_seeds[0], options=idx)
                _share_timing(lats, rows, info, only=refill)
    except _EmitFailed as e:
        raise e.__cause__ from None
    except Exception as e:  # noqa: BLE001 - an env or verifier failure must not end the evaluation
        logger.error("batch of %s/%s (episodes %s) failed: %s", rt.task_name, rt.arm.name,
                     [r for r in rows if r is not None], e)
        err = f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=5)}"
        for b in range(b_n):
            if rows[b] is not None:
                lats[b]["total_s"] = time.perf_counter() - starts[b]
                finish(b, make_record(arm=rt.arm.name, task=rt.task_name, episode_id=rows[b],
                                      seed=cfg.seed + rows[b], error=err, wall_s=time.perf_counter() - starts[b],
                                      latency=lats[b]))
        rt.broken = True
    return out


class _EmitFailed(Exception):
    """``emit`` raised (the cause): run_batch passes it on instead of recording it as an env failure."""


def _blank_latency() -> dict:
    return {"sample_s": 0.0, "stac_s": 0.0, "verify_s": 0.0, "incorporate_s": 0.0, "env_s": 0.0, "total_s": 0.0}


def _share_timing(lats: list[dict], rows: list, info: dict, only: list[int] | None = None) -> None:
    """Adds a batch replan's timings to the rows running in it (``only``: a partial reset's rows), split equally."""
    running = [b for b in (range(len(rows)) if only is None else only) if rows[b] is not None]
    for k, v in info.get("eve", {}).get("timing", {}).items():
        if running and math.isfinite(v):
            for b in running:
                if k in lats[b]:
                    lats[b][k] += v / len(running)


def _add_frames(rt: ArmRuntime, info: dict, rows: list, frames: dict) -> None:
    if frames and hasattr(rt.env.unwrapped, "get_sensor_images"):  # no camera: no video
        for b, ep in enumerate(rows):
            if ep in frames:
                frames[ep].append(_frame(rt, info, b))


def _add_timing(lat: dict, info: dict) -> None:
    for k, v in info.get("eve", {}).get("timing", {}).items():
        if k in lat and math.isfinite(v):
            lat[k] += v


def _frame(rt: ArmRuntime, info: dict, b: int = 0) -> np.ndarray:
    """Env row ``b``'s verifier camera now; at an intervention, the image the verifiers were sent."""
    try:
        outs = rt.env.get_wrapper_attr("last_outputs")
    except AttributeError:
        outs = {}
    for o in outs.get(b, []):
        if o.image_sent is not None:
            return np.asarray(o.image_sent, np.uint8)
    img = rt.env.unwrapped.get_sensor_images()[rt.task.camera]["rgb"][b]
    frame = img.cpu().numpy().astype(np.uint8)
    v = info["eve"].get("verifiers")
    if v is not None and bool(v["_reference"][b]):
        frame = cv2.rectangle(frame.copy(), (1, 1), (frame.shape[1] - 2, frame.shape[0] - 2), (255, 200, 0), 3)
    return frame


def _write_video(frames: list[np.ndarray], path: str) -> None:
    """Encodes in memory, then writes the file atomically: a full disk raises DiskFull and leaves no half video."""

    try:
        import imageio.v3 as iio  # noqa: PLC0415  optional extra: video (imageio)

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        h = min(f.shape[0] for f in frames)
        w = min(f.shape[1] for f in frames)
        data = iio.imwrite("<bytes>", np.stack([f[:h, :w] for f in frames]), extension=".mp4", fps=4,
                           macro_block_size=1)
        write_file_atomic(path, data)
    except DiskFull:
        raise
    except Exception as e:  # noqa: BLE001 - a video is a by-product: log, keep the results
        if is_disk_full(e):
            raise DiskFull(f"no space left on the device of {path} ({e})") from None
        logger.exception("could not write video %s", path)
