"""Nested, frozen configuration of an evaluation run (tyro turns every field into a flag)."""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

__all__ = ["ArmConfig", "CalibrateConfig", "VerifierBackendConfig", "EvalConfig"]


def _weights_by_kind(arm: str, weights) -> dict[str, float]:
    """``{verifier kind: weight}`` from a mapping, or from a ``(pivot, primitive)`` pair (the old form).

    Example:
        >>> _weights_by_kind("a", (0.3, 0.7))
        {'pivot': 0.3, 'primitive': 0.7}
    """
    if not isinstance(weights, Mapping):
        pair = tuple(weights)
        if len(pair) != 2:
            raise ValueError(f"arm {arm!r}: `weights` must map verifier names to weights, or be a (pivot, "
                             f"primitive) pair, got {weights}")
        weights = dict(zip(("pivot", "primitive"), pair))
    try:
        out = {str(k): float(v) for k, v in weights.items()}
    except (TypeError, ValueError):
        out = {}
    if not out or not all(math.isfinite(w) and w >= 0 for w in out.values()):
        raise ValueError(f"arm {arm!r}: `weights` must be finite numbers >= 0, got {dict(weights)}")
    return out


@dataclass(frozen=True)
class ArmConfig:
    """One arm of a paired evaluation (every arm runs on the same episode seeds).

    Attributes:
        name: the arm's label in records and tables ("base" is the unsteered reference).
        verifiers: which verifiers to ask: subset of ("pivot", "primitive"); empty = unsteered.
        weights: aggregation weight of each verifier kind, ``{"pivot": 0.3, "primitive": 0.7}``; a
            ``(pivot, primitive)`` pair is accepted and converted.
        incorporation: "guided", "average", "override" or "select".
        guidance_scale, guidance_steps: guided incorporation (scale 0 = plain re-sampling control); scale None
            (the default) = the policy's own scale, its card's ``guidance_scale`` or its family's
            (:func:`eve_gym.policies.cards.guidance_scale_of`: 2 for diffusion, 7.5 for flow matching).
        triggers: detectors composed with any-of: "stac", "progress", "fixed_rate", "always", "never",
            "random", "first_n", "budget", "dispersion", "event", "fiper" (see eve_gym.wrappers.STACMonitor; "fiper"
            reads fiper.json beside the checkpoint, ``eve-calibrate --fiper``).
        mode: STAC threshold on the "cumulative" score or the "per_step" score.
        every: replans between fixed-rate triggers.
        num_paths: candidates drawn for the Pivot verifier (3, 5 or 7; the oracle may score all K,
            which with ``incorporation="select"`` and ``triggers=("always",)`` is the best-of-K ceiling).
        oracle_error_rate: probability the oracle answers at random (maps verifier accuracy to success).
    """

    name: str = "base"
    verifiers: tuple[str, ...] = ()
    weights: Mapping[str, float] = field(default_factory=lambda: {"pivot": 0.3, "primitive": 0.7})
    incorporation: Literal["guided", "average", "override", "select"] = "guided"
    guidance_scale: float | None = None
    guidance_steps: int | None = 6
    triggers: tuple[str, ...] = ("stac",)
    mode: Literal["cumulative", "per_step"] = "per_step"
    every: int = 2
    num_paths: int = 5
    oracle_error_rate: float = 0.0
    oracle_margin_m: float = 0.0
    """Oracle Pivot answers "none" unless a drawn path beats the nominal chunk by this much (0: never)."""
    oracle_primitive_baseline: Literal["stay", "nominal"] = "stay"
    """What the oracle Primitive compares a primitive with: the TCP now ("stay") or where the nominal chunk takes
    it ("nominal"; :class:`~eve_gym.verifiers.oracle.OracleVerifier`, docs/results/diagnosis/pixel_primitive.md)."""
    primitive_magnitude_m: float = 0.05
    """Length of a Primitive nudge (oracle and VLM Primitive verifiers alike)."""
    threshold_scale: float = 1.0
    """Multiplies the calibrated threshold (trigger-threshold ablation)."""
    random_p: float = 0.5
    """"random" trigger: Bernoulli probability per replan (the matched-budget control)."""
    first_n: int = 6
    """"first_n" trigger: verify at the first n replans of an episode (front-loading)."""
    budget: int = 6
    """"budget" trigger: at most this many calls per episode."""
    budget_quantile: float = 0.75
    """"budget" trigger: fire when the score >= this quantile of the episode's scores so far."""
    budget_score: Literal["stac", "dispersion"] = "stac"
    """"budget" trigger: which per-replan score it ranks."""
    dispersion_scale: float = 1.0
    """"dispersion" trigger: multiplies the calibrated dispersion threshold (calibration.json)."""
    min_gap: int = 0
    """Replans the trigger stays silent after it fired (refractory period; 0: none)."""
    hold: int = 0
    """Replans an answer keeps guiding, shifted by the executed steps (reference hold; 0: none)."""
    hold_extend: bool = False
    """A held answer is grown back to the full chunk from the nearest fresh candidate at each held replan, so it
    guides all ``hold`` replans (:func:`eve_gym.ops.incorporation.extend_reference`); False: it runs out after
    H / n_action_steps - 1 replans (one with the shipped chunks)."""

    def __post_init__(self) -> None:
        bad = [v for v in self.verifiers if v not in ("pivot", "primitive")]
        if bad and self.verifiers != ("rollout",):  # ("rollout",): the privileged simulator verifier alone
            raise ValueError(f"`verifiers` must be a subset of ('pivot', 'primitive'), or ('rollout',), got "
                             f"{self.verifiers}")
        if not 1 <= self.num_paths <= 64:
            raise ValueError(f"`num_paths` must be in 1..64 (the VLM Pivot draws at most 7), got {self.num_paths}")
        if not self.primitive_magnitude_m > 0:
            raise ValueError(f"`primitive_magnitude_m` must be > 0, got {self.primitive_magnitude_m}")
        object.__setattr__(self, "weights", _weights_by_kind(self.name, self.weights))
        missing = [] if bad else [v for v in self.verifiers if v not in self.weights]
        if missing:
            raise ValueError(f"arm {self.name!r}: `weights` {self.weights} has no entry for {missing}")
        if self.verifiers and not bad and sum(self.weights[v] for v in self.verifiers) <= 0:
            raise ValueError(f"arm {self.name!r}: `weights` {self.weights} give zero weight to its verifiers "
                             f"{self.verifiers}")
        if self.guidance_steps is not None and self.guidance_steps < 1:
            raise ValueError(f"arm {self.name!r}: `guidance_steps` must be >= 1 or None, got {self.guidance_steps}")
        w = self.guidance_scale
        if w is not None and (isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0):
            raise ValueError(f"arm {self.name!r}: `guidance_scale` must be finite and >= 0, got {self.guidance_scale}")
        if self.every < 1:
            raise ValueError(f"arm {self.name!r}: `every` must be >= 1, got {self.every}")
        for k in ("min_gap", "hold"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"arm {self.name!r}: `{k}` must be an int >= 0, got {v!r}")
        if not isinstance(self.hold_extend, bool):
            raise ValueError(f"arm {self.name!r}: `hold_extend` must be a bool, got {self.hold_extend!r}")
        if self.hold_extend and not self.hold:
            raise ValueError(f"arm {self.name!r}: `hold_extend` extends a held answer: it needs `hold` >= 1")
        if not 0.0 <= self.oracle_error_rate <= 1.0:
            raise ValueError(f"arm {self.name!r}: `oracle_error_rate` must be in [0, 1], got {self.oracle_error_rate}")
        if self.oracle_primitive_baseline not in ("stay", "nominal"):
            raise ValueError(f"arm {self.name!r}: `oracle_primitive_baseline` must be 'stay' or 'nominal', got "
                             f"{self.oracle_primitive_baseline!r}")
        if not math.isfinite(self.threshold_scale) or self.threshold_scale <= 0:
            raise ValueError(f"arm {self.name!r}: `threshold_scale` must be > 0, got {self.threshold_scale}")


@dataclass(frozen=True)
class VerifierBackendConfig:
    """Which verifiers answer: the privileged-state oracle (offline default) or a VLM server."""

    backend: Literal["oracle", "vlm", "pixel"] = "oracle"
    """"oracle" reads simulator state (no VLM); "vlm" asks an OpenAI-compatible server (vLLM);
    "pixel" starts the image-only verifier server on loopback and asks it through the VLM path."""
    vlm_base_url: tuple[str, ...] = ("http://127.0.0.1:8000/v1",)
    """One or more OpenAI-compatible endpoints (least-loaded routing)."""
    vlm_model: str = "Qwen/Qwen2.5-VL-72B-Instruct"
    vlm_timeout_s: float = 60.0
    vlm_max_concurrency: int = 8
    image_size: int = 448
    """Client-side image size sent to the VLM (a multiple of 28 for Qwen-VL)."""
    sensor_size: int = 256
    """Render resolution of the verifier camera."""

    def __post_init__(self) -> None:
        if self.backend not in ("oracle", "vlm", "pixel"):
            raise ValueError(f"`verifiers` must be 'oracle', 'vlm' or 'pixel', got {self.backend!r}")
        if not self.vlm_base_url or not all(u.startswith(("http://", "https://")) for u in self.vlm_base_url):
            raise ValueError(f"`vlm_base_url` must be http(s):// URLs, got {list(self.vlm_base_url)}")
        if not self.vlm_model:
            raise ValueError("`vlm_model` must be a model name, got ''")
        if not self.vlm_timeout_s > 0:
            raise ValueError(f"`vlm_timeout_s` must be > 0, got {self.vlm_timeout_s}")
        if self.vlm_max_concurrency < 1:
            raise ValueError(f"`vlm_max_concurrency` must be >= 1, got {self.vlm_max_concurrency}")
        if self.image_size < 28 or self.image_size % 28:
            raise ValueError(f"`image_size` must be a positive multiple of 28 (Qwen-VL patches), got {self.image_size}")
        if self.sensor_size < 16:
            raise ValueError(f"`sensor_size` must be >= 16 pixels, got {self.sensor_size}")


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
    sampling: tuple[str, ...] = ()
    """Stochastic sampling options of the policy, ``KEY=VALUE`` (``temperature``, ``mix``, ``mix_steps``,
    ``keep_nominal``; eve_gym.policies.modeling.SamplingOptions); () = the shipped sampler."""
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
    max_episode_steps: int | None = None
    """Episode horizon in env steps; None = the task's horizon (``TaskAdapter.horizon``). Short runs, tests."""
    overwrite: bool = False
    """Replace the results already in ``out`` (without it, or ``resume``, such a folder is refused)."""
    max_consecutive_errors: int = 10
    """Stop the run after this many episodes in a row ended with an error (a broken env, not bad luck)."""
    episode_timeout_s: float | None = None
    """Wall-clock limit of one episode, in seconds: a worker still in it is killed and replaced, the episode
    recorded as an error. Set, episodes run in worker processes even with ``workers=1``. None: no limit."""
    startup_timeout_s: float | None = None
    """Wall-clock limit of a worker process's (or Ray actor's) start-up, in seconds: one whose imports or
    initializer hang is killed and replaced, its episode run by the next. None: ``episode_timeout_s``.
    Set, episodes run in worker processes even with ``workers=1``."""
    accept_modified_weights: bool = False
    """Load a checkpoint whose weights no longer match the SHA-256 in its card (local experiments only)."""
    num_envs: int = 1
    """Envs stepped together in one stack per worker (B): its episodes run B at a time, each finished env
    reset on its own with the next episode's seed; the records are those of single-env runs."""
    sim_backend: str = "cpu"
    """"cpu" (B SAPIEN CPU envs as one batched env) or "gpu" (ManiSkill's batched GPU env; needs CUDA)."""
    device: str = "cpu"
    """Where the policy and its candidates, STAC, aggregation and guidance run: "cpu", "cuda" or "auto"."""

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
        if self.num_candidates < 2:
            raise ValueError(f"`num_candidates` must be >= 2 (STAC compares candidate sets), got {self.num_candidates}")
        if self.videos < 0:
            raise ValueError(f"`videos` must be >= 0, got {self.videos}")
        if self.seed < 0:
            raise ValueError(f"`seed` must be >= 0, got {self.seed}")
        if isinstance(self.num_envs, bool) or not isinstance(self.num_envs, int) or self.num_envs < 1:
            raise ValueError(f"`num_envs` must be an int >= 1, got {self.num_envs!r}")
        if self.sim_backend not in ("cpu", "gpu"):
            raise ValueError(f"`sim_backend` must be 'cpu' or 'gpu', got {self.sim_backend!r}")
        if self.device not in ("cpu", "cuda", "auto"):
            raise ValueError(f"`device` must be 'cpu', 'cuda' or 'auto', got {self.device!r}")
        if self.torch_threads < 1:
            raise ValueError(f"`torch_threads` must be >= 1, got {self.torch_threads}")
        if self.max_consecutive_errors < 1:
            raise ValueError(f"`max_consecutive_errors` must be >= 1, got {self.max_consecutive_errors}")
        for name in ("episode_timeout_s", "startup_timeout_s"):
            limit = getattr(self, name)
            if limit is not None and not (math.isfinite(limit) and limit > 0):
                raise ValueError(f"`{name}` must be finite seconds > 0, got {limit}")
        if self.stac_threshold is not None and not (math.isfinite(self.stac_threshold) and self.stac_threshold >= 0):
            raise ValueError(f"`stac_threshold` must be finite and >= 0, got {self.stac_threshold}")
        if self.resume and self.overwrite:
            raise ValueError("`resume` and `overwrite` exclude each other: pick one")
        if not self.tasks:
            raise ValueError("`tasks` must name at least one task")


@dataclass
class CalibrateConfig:
    """``eve-calibrate``'s settings (every field a flag); the procedure is :func:`eve_gym.eval.calibrate.calibrate`."""

    task: str = "PickCube-v1"
    """Task whose nominal rollouts calibrate the threshold."""
    policy: str | None = None
    """Checkpoint name or folder (None = the task's shipped default)."""
    calib_episodes: int = 50
    calib_seed: int = 5000
    eval_tasks: tuple[str, ...] = ("PickCube-v1", "PickCube-v1@qpos0.2")
    eval_episodes: int = 50
    eval_seed: int = 6000
    num_candidates: int = 40
    quantile: float = 0.95
    progress_window: int = 3
    progress_min_delta: float = 0.005
    fixed_every: int = 2
    first_n: int = 6
    """"first_n" row: the first n replans alarm."""
    random_p: float = 0.5
    """"random" row: Bernoulli probability per replan (seeded per episode)."""
    budget: int = 6
    budget_quantile: float = 0.75
    """"budget" row: at most ``budget`` alarms, on STAC scores >= this running quantile."""
    conformal_alpha: float = 0.05
    """Split-conformal thresholds: false-alarm rate at most alpha on successful nominal episodes."""
    target_rates: tuple[float, ...] = (0.1, 0.25, 0.5)
    """Also set thresholds that alarm at these fractions of nominal replans."""
    early_replans: int = 5
    """"AUROC<n": each statistic over the first n replans only (timeliness)."""
    out: str = "outputs/calibration"
    write_checkpoint: bool = False
    torch_threads: int = 1
    fiper: bool = False
    """Calibrate FIPER's trigger (module docstring, 3.): writes fiper.json and fiper_rnd.safetensors; with
    --write-checkpoint these two beside the checkpoint instead of calibration.json."""
    fiper_window: int = 3
    """FIPER: replans each score is averaged over before it meets its threshold."""
    fiper_seed: int = 0
    """FIPER: seed of the RND networks, of the predictor's fit and of the split into halves."""
    fiper_fit_steps: int = 500
    """FIPER: Adam steps fitting the RND predictor."""
