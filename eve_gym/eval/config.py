"""Nested, frozen configuration of an evaluation run (tyro turns every field into a flag)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

__all__ = ["ArmConfig", "VerifierBackendConfig", "EvalConfig"]


@dataclass(frozen=True)
class ArmConfig:
    """One arm of a paired evaluation (every arm runs on the same episode seeds).

    Attributes:
        name: the arm's label in records and tables ("base" is the unsteered reference).
        verifiers: which verifiers to ask: subset of ("pivot", "primitive"); empty = unsteered.
        weights: per-verifier weights (``pivot``, ``primitive``) for the aggregation.
        incorporation: "guided", "average", "override" or "select".
        guidance_scale, guidance_steps: guided incorporation (scale 0 = plain re-sampling control).
        triggers: detectors composed with any-of: "stac", "progress", "fixed_rate", "always", "never".
        mode: STAC threshold on the "cumulative" score or the "per_step" score.
        every: replans between fixed-rate triggers.
        num_paths: candidates drawn for the Pivot verifier (3, 5 or 7; the oracle may score all K,
            which with ``incorporation="select"`` and ``triggers=("always",)`` is the best-of-K ceiling).
        oracle_error_rate: probability the oracle answers at random (maps verifier accuracy to success).
    """

    name: str = "base"
    verifiers: tuple[str, ...] = ()
    weights: tuple[float, float] = (0.3, 0.7)
    incorporation: Literal["guided", "average", "override", "select"] = "guided"
    guidance_scale: float = 2.0
    guidance_steps: int | None = 6
    triggers: tuple[str, ...] = ("stac",)
    mode: Literal["cumulative", "per_step"] = "per_step"
    every: int = 2
    num_paths: int = 5
    oracle_error_rate: float = 0.0
    threshold_scale: float = 1.0
    """Multiplies the calibrated threshold (trigger-threshold ablation)."""

    def __post_init__(self) -> None:
        bad = [v for v in self.verifiers if v not in ("pivot", "primitive")]
        if bad:
            raise ValueError(f"`verifiers` must be a subset of ('pivot', 'primitive'), got {self.verifiers}")
        if not 1 <= self.num_paths <= 64:
            raise ValueError(f"`num_paths` must be in 1..64 (the VLM Pivot draws at most 7), got {self.num_paths}")


@dataclass(frozen=True)
class VerifierBackendConfig:
    """Which verifiers answer: the privileged-state oracle (offline default) or a VLM server."""

    backend: Literal["oracle", "vlm"] = "oracle"
    """"oracle" reads simulator state (no VLM); "vlm" asks an OpenAI-compatible server (vLLM)."""
    vlm_base_url: tuple[str, ...] = ("http://127.0.0.1:8000/v1",)
    """One or more OpenAI-compatible endpoints (least-loaded routing)."""
    vlm_model: str = "Qwen/Qwen2.5-VL-72B-Instruct"
    vlm_timeout_s: float = 60.0
    vlm_max_concurrency: int = 8
    image_size: int = 448
    """Client-side image size sent to the VLM (a multiple of 28 for Qwen-VL)."""
    sensor_size: int = 256
    """Render resolution of the verifier camera."""


@dataclass(frozen=True)
class EvalConfig:
    """An evaluation: tasks x arms x episodes, paired on seeds."""

    tasks: tuple[str, ...] = ("PickCube-v1@qpos0.2",)
    """Task ids, optionally with a shift: "<env id>@qpos0.2", "@anoise0.3", "@delay1" (joined by +)."""
    arms: tuple[ArmConfig, ...] = (ArmConfig(),)
    episodes: int = 75
    """Episodes per task and arm (>= 75 is SimplerEnv's minimum; fewer are flagged as under-powered)."""
    seed: int = 1000
    """Episode i uses seed + i in every arm (common random numbers)."""
    num_candidates: int = 40
    policy: str | None = None
    """Checkpoint name or folder; None = the task's shipped default."""
    verifier: VerifierBackendConfig = field(default_factory=VerifierBackendConfig)
    stac_threshold: float | None = None
    """None = the calibrated threshold shipped with the checkpoint (calibration.json)."""
    out: str | None = None
    """Output folder; None = outputs/eval/<date>/<time>_<preset>."""
    resume: bool = False
    workers: int = 1
    """Worker processes (ManiSkill's CPU backend refuses num_envs > 1, so parallel envs are processes)."""
    shard_id: int = 0
    num_shards: int = 1
    videos: int = 0
    """Record this many episodes per (task, arm) as mp4 with the overlays drawn at interventions."""
    audit: bool = True
    """Save every verifier call (image as sent, prompt, reply) under <out>/verifier_calls/."""
    torch_threads: int = 1
    """Threads per worker; more than the free cores makes batched sampling ~10x slower."""
    reconfigure: bool = True
    """Reconfigure the scene every episode (ManiSkill's evaluation protocol)."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"`episodes` must be >= 1, got {self.episodes}")
        if not self.arms:
            raise ValueError("`arms` must name at least one arm")
        names = [a.name for a in self.arms]
        if len(set(names)) != len(names):
            raise ValueError(f"arm names must be unique, got {names}")
        if not 0 <= self.shard_id < self.num_shards:
            raise ValueError(f"`shard_id` must be in [0, num_shards), got {self.shard_id} of {self.num_shards}")
        if self.workers < 1:
            raise ValueError(f"`workers` must be >= 1, got {self.workers}")
