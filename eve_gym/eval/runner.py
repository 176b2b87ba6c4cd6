"""Runs the episodes of an evaluation: builds each arm's stack, steps it, turns info into records."""
from __future__ import annotations

import json
import logging
import math
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eve_gym.eval.config import ArmConfig, EvalConfig
from eve_gym.eval.records import make_record

__all__ = ["ArmRuntime", "arm_guidance_scale", "resolve_guidance_scales", "run_episode", "load_threshold"]

logger = logging.getLogger(__name__)

DEFAULT_THRESHOLDS = {"per_step": 0.1, "cumulative": 1.0}


def load_threshold(policy, mode: str, override: float | None, num_candidates: int) -> tuple[float, str]:
    """The STAC threshold and where it came from (calibration.json beside the checkpoint)."""
    if override is not None:
        return float(override), "command line"
    folder = getattr(policy, "checkpoint_dir", None)
    path = Path(folder) / "calibration.json" if folder else None
    # a RemoteChunkPolicy carries the calibration.json its server sent in the metadata
    cal = getattr(policy, "calibration", None)
    if cal is None and path is not None and path.is_file():
        cal = json.loads(path.read_text())
    if cal is not None:
        path = path if path is not None else f"{getattr(policy, 'url', 'policy')} metadata"
        if int(cal.get("num_candidates", num_candidates)) != num_candidates:
            logger.warning("calibration at K=%s used with K=%s: the MMD floor (~2/K) differs",
                           cal.get("num_candidates"), num_candidates)
        return float(cal["thresholds"][mode]), str(path)
    logger.warning("no calibration.json for this policy: using the default %s threshold %s",
                   mode, DEFAULT_THRESHOLDS[mode])
    return DEFAULT_THRESHOLDS[mode], "default (uncalibrated)"


def arm_guidance_scale(arm: ArmConfig, policy) -> tuple[float, str]:
    """The guidance scale ``arm`` steers ``policy`` at, and where it came from: the arm's own (a preset's
    ablation or ``--guidance-scale``), else the policy's (:func:`eve_gym.policies.cards.guidance_scale_of`)."""
    if arm.guidance_scale is not None:
        return float(arm.guidance_scale), "arm"
    from eve_gym.policies.cards import guidance_scale_of

    return guidance_scale_of(policy)


def resolve_guidance_scales(cfg: EvalConfig) -> dict[str, dict[str, dict[str, Any]]]:
    """``{task: {arm: {"scale", "source"}}}`` for every steered arm of ``cfg``: what its manifest records.

    Loads each policy an arm without its own scale needs, once (a server: one connection, closed after); a
    policy that does not load is recorded as ``{"scale": None, "source": "unresolved: <error>"}`` (its episodes
    record the error itself).
    """
    from eve_gym.policies.factory import default_checkpoint, load_policy
    from eve_gym.tasks.adapters import get_task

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


def _verifiers(arm: ArmConfig, cfg: EvalConfig, task, seed: int, env=None, policy=None):
    names, vs = [], []
    if arm.verifiers == ("rollout",):  # the privileged simulator verifier, whatever the backend
        from eve_gym.verifiers.rollout import RolloutVerifier

        look = int(getattr(task, "rollout_lookahead", 0))  # gym tasks: continue with the policy's mean action
        return [RolloutVerifier(env, num_paths=None if arm.num_paths >= cfg.num_candidates else arm.num_paths,
                                lookahead=look, continuation=task.rollout_continuation(policy) if look else None)], \
            {"rollout": 1.0}
    if cfg.verifier.backend == "oracle":
        from eve_gym.verifiers.oracle import OracleVerifier

        for kind in arm.verifiers:
            vs.append(OracleVerifier(kind, target_fn=task.oracle, num_paths=arm.num_paths, camera=task.camera,
                                     error_rate=arm.oracle_error_rate, pivot_margin_m=arm.oracle_margin_m,
                                     magnitude_m=arm.primitive_magnitude_m, seed=seed))
            names.append(f"oracle-{kind}")
    else:
        from eve_gym.verifiers.client import VLMClient
        from eve_gym.verifiers.pivot import PivotVerifier
        from eve_gym.verifiers.primitive import PrimitiveVerifier

        v = cfg.verifier
        urls, model = list(v.vlm_base_url), v.vlm_model
        if v.backend == "pixel":  # the image-only verifier on loopback, one per worker process
            from eve_gym.testing.pixel_server import MODEL, shared_server

            urls, model = [shared_server().base_url], MODEL
        for kind in arm.verifiers:
            client = VLMClient(urls, model, timeout_s=v.vlm_timeout_s,
                               max_concurrency=v.vlm_max_concurrency, image_size=v.image_size)
            vs.append(PivotVerifier(client, num_paths=arm.num_paths, camera=task.camera, seed=seed)
                      if kind == "pivot" else PrimitiveVerifier(client, camera=task.camera,
                                                                magnitude_m=arm.primitive_magnitude_m, seed=seed))
            names.append(vs[-1].name)
    weights = {n: arm.weights[k] for n, k in zip(names, arm.verifiers)}
    return vs, weights


class ArmRuntime:
    """An env + policy + stack for one (task, arm), reused across episodes in a worker."""

    def __init__(self, task_name: str, arm: ArmConfig, cfg: EvalConfig, out_dir: str | None) -> None:
        from eve_gym.eval.calibrate import arm_trigger_options
        from eve_gym.policies.factory import default_checkpoint, load_policy
        from eve_gym.stack import make_steered
        from eve_gym.tasks.adapters import get_task, make_task_env

        task, _ = get_task(task_name)
        self.policy = load_policy(cfg.policy or default_checkpoint(task.env_id),
                                  accept_modified_weights=getattr(cfg, "accept_modified_weights", False))
        if cfg.sampling:
            from eve_gym.policies.modeling import parse_sampling

            self.policy.set_sampling(**parse_sampling(cfg.sampling))
        meta = self.policy.metadata
        if meta.env_id != task.env_id:
            logger.warning("policy trained on %s evaluated on %s", meta.env_id, task.env_id)
        horizon = getattr(cfg, "max_episode_steps", None)
        self.task, env = make_task_env(task_name, meta.control_mode, sensor_size=cfg.verifier.sensor_size,
                                       **({"max_episode_steps": horizon} if horizon else {}))
        self.threshold, self.threshold_source = load_threshold(self.policy, arm.mode, cfg.stac_threshold,
                                                               cfg.num_candidates)
        self.guidance_scale, self.guidance_source = arm_guidance_scale(arm, self.policy)
        vs, weights = _verifiers(arm, cfg, self.task, cfg.seed, env=env, policy=self.policy)
        audit = None
        if vs and cfg.audit and out_dir:
            from eve_gym.verifiers.audit import AuditLog

            audit = AuditLog(Path(out_dir) / "verifier_calls" / f"{task_name.replace('@', '_')}__{arm.name}")
        self.env = make_steered(env, self.policy, verifiers=vs, task=self.task, num_candidates=cfg.num_candidates,
                                threshold=self.threshold * arm.threshold_scale, mode=arm.mode, triggers=arm.triggers,
                                every=arm.every, weights=weights, incorporation=arm.incorporation,
                                trigger_options=arm_trigger_options(arm, self.policy, cfg.num_candidates),
                                guidance_scale=self.guidance_scale, guidance_steps=arm.guidance_steps,
                                hold=arm.hold, audit=audit, seed=cfg.seed)
        self.arm, self.task_name, self.cfg, self.audit = arm, task_name, cfg, audit

    def close(self) -> None:
        self.env.close()


def _f(x) -> float:
    v = float(torch.as_tensor(x).reshape(-1)[0])
    return v


def run_episode(rt: ArmRuntime, episode_id: int, *, video_path: str | None = None) -> dict[str, Any]:
    """Runs one episode of ``rt``'s arm with seed ``cfg.seed + episode_id``; never raises."""
    from eve_gym.wrappers import nominal_chunk
    from eve_gym.wrappers.verifier_ensemble import intervention_log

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
        ep, st = eve["episode"], eve["stac"]
        v = eve.get("verifiers")
        inc = eve.get("incorporation")
        rec = make_record(
            arm=rt.arm.name, task=rt.task_name, episode_id=episode_id, seed=seed,
            success_once=bool(ep["success_once"][0]), success_at_end=bool(ep["success_at_end"][0]),
            length=int(ep["episode_len"][0]), **{"return": _f(ep["return"])}, subtask=rt.task.subtask,
            failure_label=(ep.get("labels") or [None])[0] or "unknown",
            events=list((ep.get("events") or [[]])[0] or []),
            triggers=int(st["num_triggers"][0]), interventions=interventions,
            verifier_calls=int(v["num_calls"][0]) if v else 0, abstentions=int(v["num_abstentions"][0]) if v else 0,
            fallbacks=int(v["num_fallbacks"][0]) if v else 0, diverged=int(inc["num_diverged"][0]) if inc else 0,
            stac_max=_f(st["max_score"]), stac_cum=_f(st["cumulative"]), latency=lat,
            wall_s=time.perf_counter() - t0,
            extra={"cumulative_force": _f(ep["cumulative_force"]), "threshold": rt.threshold,
                   **({"guidance_scale": rt.guidance_scale} if rt.arm.verifiers else {}),
                   **({"held": int(inc["num_held"][0])} if inc is not None and rt.arm.hold else {}),
                   **({"interventions": log} if (log := intervention_log(rt.env)) else {})})
    except Exception as e:  # noqa: BLE001 - an env or verifier failure must not end the evaluation
        from eve_gym.eval.records import DiskFull, is_disk_full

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


def _add_timing(lat: dict, info: dict) -> None:
    for k, v in info.get("eve", {}).get("timing", {}).items():
        if k in lat and math.isfinite(v):
            lat[k] += v


def _frame(rt: ArmRuntime, info: dict) -> np.ndarray:
    """The verifier camera now; at an intervention, the image the verifiers were sent."""
    try:
        outs = rt.env.get_wrapper_attr("last_outputs")
    except AttributeError:
        outs = {}
    for o in outs.get(0, []):
        if o.image_sent is not None:
            return np.asarray(o.image_sent, np.uint8)
    img = rt.env.unwrapped.get_sensor_images()[rt.task.camera]["rgb"][0]
    frame = img.cpu().numpy().astype(np.uint8)
    v = info["eve"].get("verifiers")
    if v is not None and bool(v["_reference"][0]):
        import cv2
        frame = cv2.rectangle(frame.copy(), (1, 1), (frame.shape[1] - 2, frame.shape[0] - 2), (255, 200, 0), 3)
    return frame


def _write_video(frames: list[np.ndarray], path: str) -> None:
    """Encodes in memory, then writes the file atomically: a full disk raises DiskFull and leaves no half video."""
    from eve_gym.eval.records import DiskFull, is_disk_full, write_file_atomic

    try:
        import imageio.v3 as iio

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
