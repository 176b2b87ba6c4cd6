"""One builder: a task name and an arm -> the steered env that ``eve-eval`` runs for that arm (``eve_gym.make``).

The path from a task name to a steered env is: the task and its shifts (:func:`~eve_gym.tasks.registry.get_task`),
the policy (the task's shipped default, a checkpoint name or folder, or a ``ws://`` url:
:func:`~eve_gym.policies.factory.load_policy`), the env in the policy's control mode with the task's horizon and
the shifts applied (:func:`~eve_gym.tasks.adapters.make_task_env`), the STAC threshold from the policy's
calibration, the guidance scale from the arm or the policy's card, the verifiers from the factory
(:func:`eve_gym.verifiers.factory.make_verifiers`), and the stack around them (:func:`eve_gym.stack.make_steered`).
:func:`build_arm` is that path, once: ``eve-eval``'s workers (:class:`eve_gym.eval.runner.ArmRuntime`),
``eve-verify``, the benchmarks and the scripts all build through it; :func:`make` is its front door for the
library, with an arm of :data:`eve_gym.eval.presets.ARMS` by name and ``eve-eval``'s defaults.

Example (README.md steps one; bad input fails in one line before any env is built):

    >>> make("PickCube-v1", arm="no_such_arm")
    Traceback (most recent call last):
    ...
    eve_gym.eval.preflight.ConfigError: arm: unknown arm 'no_such_arm'; known: ['alg1', ...]
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eve_gym.eval.config import ArmConfig, EvalConfig, VerifierBackendConfig
from eve_gym.eval.preflight import ConfigError, check_policies, check_scaling, check_tasks, check_vlm
from eve_gym.eval.presets import ARMS, DEFAULT_ARM
from eve_gym.eval.trigger_options import arm_trigger_options
from eve_gym.policies.cards import guidance_scale_of
from eve_gym.policies.factory import default_checkpoint, load_policy
from eve_gym.policies.modeling import parse_sampling
from eve_gym.sim import resolve_device
from eve_gym.stack import make_steered
from eve_gym.tasks import adapters  # make_task_env, called through its module (tests stand in for it there)
from eve_gym.tasks.registry import get_task
from eve_gym.vector import CPUVectorEnv, ToCPU
from eve_gym.verifiers.audit import AuditLog
from eve_gym.verifiers.factory import check_backend, make_verifiers

__all__ = [
    "DEFAULT_THRESHOLDS",
    "Steered",
    "arm_guidance_scale",
    "arm_verifiers",
    "build",
    "build_arm",
    "configure",
    "describe",
    "load_threshold",
    "make",
]

logger = logging.getLogger(__name__)

DEFAULT_THRESHOLDS = {"per_step": 0.1, "cumulative": 1.0}

_ARM_FIELDS = {f.name for f in dataclasses.fields(ArmConfig)} - {"name"}
_VERIFIER_FIELDS = {f.name for f in dataclasses.fields(VerifierBackendConfig)} - {"backend"}
#: the fields of EvalConfig that shape a stack (the rest say how many episodes run where)
_EVAL_FIELDS = (
    "seed",
    "num_candidates",
    "sampling",
    "stac_threshold",
    "max_episode_steps",
    "num_envs",
    "sim_backend",
    "device",
    "accept_modified_weights",
)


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
            logger.warning(
                "calibration at K=%s used with K=%s: the MMD floor (~2/K) differs",
                cal.get("num_candidates"),
                num_candidates,
            )
        return float(cal["thresholds"][mode]), str(path)
    logger.warning(
        "no calibration.json for this policy: using the default %s threshold %s", mode, DEFAULT_THRESHOLDS[mode]
    )
    return DEFAULT_THRESHOLDS[mode], "default (uncalibrated)"


def arm_guidance_scale(arm: ArmConfig, policy) -> tuple[float, str]:
    """The guidance scale ``arm`` steers ``policy`` at, and where it came from: the arm's own (a preset's
    ablation or ``--guidance-scale``), else the policy's (:func:`eve_gym.policies.cards.guidance_scale_of`)."""
    if arm.guidance_scale is not None:
        return float(arm.guidance_scale), "arm"

    return guidance_scale_of(policy)


def arm_verifiers(arm: ArmConfig, cfg: EvalConfig, task, seed: int, env=None, policy=None):
    """``(verifiers, {name: weight})`` of ``arm`` with ``cfg``'s backend (the factory's options from both)."""
    if not arm.verifiers:
        return [], {}
    v = cfg.verifier
    return make_verifiers(
        v.backend,
        arm.verifiers,
        arm.weights,
        task=task,
        seed=seed,
        num_paths=arm.num_paths,
        magnitude_m=arm.primitive_magnitude_m,
        error_rate=arm.oracle_error_rate,
        margin_m=arm.oracle_margin_m,
        primitive_baseline=arm.oracle_primitive_baseline,
        base_urls=v.vlm_base_url,
        model=v.vlm_model,
        timeout_s=v.vlm_timeout_s,
        max_concurrency=v.vlm_max_concurrency,
        image_size=v.image_size,
        env=env,
        policy=policy,
        num_candidates=cfg.num_candidates,
    )


@dataclass
class Steered:
    """A built (task, arm): the outermost wrapper ``env`` and what went into it."""

    env: Any
    policy: Any
    task: Any
    """The :class:`~eve_gym.tasks.registry.TaskAdapter` (its shift applied)."""
    task_name: str
    arm: ArmConfig
    cfg: EvalConfig
    verifiers: list
    weights: dict
    threshold: float
    threshold_source: str
    guidance_scale: float
    guidance_source: str
    device: str
    num_envs: int
    audit: Any = None

    def close(self) -> None:
        self.env.close()


def build_arm(
    task_name: str,
    arm: ArmConfig,
    cfg: EvalConfig,
    *,
    out_dir: str | None = None,
    policy=None,
    extra_verifiers: Sequence = (),
    env_kwargs: Mapping[str, Any] | None = None,
    track_events: bool = True,
) -> Steered:
    """The stack ``eve-eval`` runs for ``(task_name, arm)`` under ``cfg``: the one place that assembles it.

    ``policy``: an already loaded ChunkPolicy to steer instead of loading ``cfg.policy`` (or the task's default).
    ``out_dir``: with ``cfg.audit``, every verifier call is saved under ``<out_dir>/verifier_calls/<task>__<arm>``.
    ``extra_verifiers``: observers asked beside the arm's verifiers at weight 0 (they never steer; their
    outputs reach the audit log), e.g. a probe that measures the prompt images.
    ``env_kwargs``: what the task env is built with (:func:`eve_gym.tasks.adapters.make_task_env`) instead of
    ``eve-eval``'s ``sensor_size=cfg.verifier.sensor_size`` (:func:`_sensor_kwargs`: a task's own size wins over
    the default) (``eve-calibrate``: ``{"render_mode": None}``, the
    task's own sensors); ``track_events``: False builds the stack without the failure classifier's events
    (:func:`eve_gym.stack.make_steered`; ``eve-calibrate``'s rollouts need none).
    """
    task, _ = get_task(task_name)
    if policy is None:
        policy = load_policy(
            cfg.policy or default_checkpoint(task.env_id),
            accept_modified_weights=getattr(cfg, "accept_modified_weights", False),
        )
    if cfg.sampling:
        policy.set_sampling(**parse_sampling(cfg.sampling))
    meta = policy.metadata
    if meta.env_id != task.env_id:
        logger.warning("policy trained on %s evaluated on %s", meta.env_id, task.env_id)
    horizon, num_envs = getattr(cfg, "max_episode_steps", None), int(getattr(cfg, "num_envs", 1))
    task, env = _task_env(
        task_name,
        meta.control_mode,
        num_envs,
        getattr(cfg, "sim_backend", "cpu"),
        **(_sensor_kwargs(task, cfg) if env_kwargs is None else dict(env_kwargs)),
        **({"max_episode_steps": horizon} if horizon else {}),
    )
    device = _place_policy(policy, getattr(cfg, "device", "cpu"))
    threshold, threshold_source = load_threshold(policy, arm.mode, cfg.stac_threshold, cfg.num_candidates)
    scale, scale_source = arm_guidance_scale(arm, policy)
    vs, weights = arm_verifiers(arm, cfg, task, cfg.seed, env=env, policy=policy)
    if extra_verifiers:
        vs, weights = [*vs, *extra_verifiers], {**weights, **{v.name: 0.0 for v in extra_verifiers}}
    audit = None
    if vs and cfg.audit and out_dir:
        audit = AuditLog(Path(out_dir) / "verifier_calls" / f"{task_name.replace('@', '_')}__{arm.name}")
    env = make_steered(
        env,
        policy,
        verifiers=vs,
        task=task,
        num_candidates=cfg.num_candidates,
        threshold=threshold * arm.threshold_scale,
        mode=arm.mode,
        triggers=arm.triggers,
        every=arm.every,
        weights=weights,
        incorporation=arm.incorporation,
        trigger_options=arm_trigger_options(arm, policy, cfg.num_candidates),
        guidance_scale=scale,
        guidance_steps=arm.guidance_steps,
        hold=arm.hold,
        hold_extend=arm.hold_extend,
        audit=audit,
        seed=cfg.seed,
        track_events=track_events,
    )
    return Steered(
        env=env,
        policy=policy,
        task=task,
        task_name=task_name,
        arm=arm,
        cfg=cfg,
        verifiers=vs,
        weights=weights,
        threshold=threshold,
        threshold_source=threshold_source,
        guidance_scale=scale,
        guidance_source=scale_source,
        device=device,
        num_envs=num_envs,
        audit=audit,
    )


_DEFAULT_SENSOR_SIZE = {f.name: f.default for f in dataclasses.fields(VerifierBackendConfig)}["sensor_size"]


def _sensor_kwargs(task, cfg) -> dict[str, Any]:
    """The verifier camera's resolution the task env is built with: a ``cfg.verifier.sensor_size`` set away from
    its default (``eve-eval --sensor-size``, ``make(..., sensor_size=...)``) wins; else a sensor size the task's own
    ``env_kwargs`` set (``sensor_size`` / ``sensor_configs``, left to :func:`~eve_gym.tasks.adapters.make_task_env`);
    else the default. (An explicit ``--sensor-size`` equal to the default reads as the default.)"""
    size = cfg.verifier.sensor_size
    own = getattr(task, "env_kwargs", None) or {}
    if size == _DEFAULT_SENSOR_SIZE and ("sensor_size" in own or "sensor_configs" in own):
        return {}
    return {"sensor_size": size}


def _task_env(task_name: str, control_mode: str, num_envs: int, sim_backend: str, **kwargs):
    """``(task, env)``: one task env, B of them as one :class:`~eve_gym.vector.CPUVectorEnv` (each with
    its own shift wrappers, so every row draws its shift from its own episode seed), or the GPU env."""
    if sim_backend == "gpu":
        task, env = adapters.make_task_env(task_name, control_mode, num_envs=num_envs, sim_backend="gpu", **kwargs)
        return task, ToCPU(env)
    if num_envs == 1:
        return adapters.make_task_env(task_name, control_mode, **kwargs)

    tasks = []

    def one():
        task, env = adapters.make_task_env(task_name, control_mode, **kwargs)
        tasks.append(task)
        return env

    env = CPUVectorEnv.build(one, num_envs)
    return tasks[0], env


def _place_policy(policy, device: str) -> str:
    """Moves a torch policy to ``device`` ("cpu", "cuda", "auto"); returns the device it runs on."""

    dev = resolve_device(device)
    if dev != "cpu" and callable(getattr(policy, "to", None)):
        policy.to(dev)
    return dev


def configure(
    task: str,
    arm: str | ArmConfig = DEFAULT_ARM,
    policy: str | None = None,
    verifiers: str | VerifierBackendConfig = "oracle",
    **overrides,
) -> tuple[ArmConfig, EvalConfig]:
    """``(arm, cfg)`` for :func:`build_arm`: ``eve-eval``'s defaults with the arguments applied; nothing is built.

    ``arm``: a name of :data:`eve_gym.eval.presets.ARMS` or an ArmConfig; ``policy``: a checkpoint name, folder
    or ``ws://`` url (None: the task's shipped default); ``verifiers``: a backend of
    :data:`eve_gym.verifiers.factory.BACKENDS` or a VerifierBackendConfig. ``overrides``: fields of ArmConfig
    (``guidance_scale``, ``triggers``, ``hold``, ...), of VerifierBackendConfig (``vlm_base_url``, ``vlm_model``,
    ``vlm_timeout_s``, ``vlm_max_concurrency``, ``image_size``, ``sensor_size``) and the stack's fields of
    EvalConfig (``seed``, ``num_candidates``, ``stac_threshold``, ``max_episode_steps``, ``num_envs``, ...).
    ``verifiers="rollout"`` makes a steered arm ask the rollout verifier alone. As on ``eve-eval``'s command line,
    ``guidance_scale`` and ``guidance_steps`` apply to a steered arm only.

    Raises:
        eve_gym.eval.preflight.ConfigError: one line naming the bad argument (an unknown task, arm, backend or
            option, a bad value).
    """

    unknown = sorted(set(overrides) - _ARM_FIELDS - _VERIFIER_FIELDS - set(_EVAL_FIELDS))
    if unknown:
        raise ConfigError(
            f"unknown option {unknown[0]!r}; options are the fields of ArmConfig, "
            f"VerifierBackendConfig and {', '.join(_EVAL_FIELDS)}"
        )
    if isinstance(arm, str):
        if arm not in ARMS:
            raise ConfigError(f"arm: unknown arm {arm!r}; known: {sorted(ARMS)}")
        arm = ARMS[arm]
    elif not isinstance(arm, ArmConfig):
        raise ConfigError(f"arm: an arm name or an ArmConfig, got {type(arm).__name__}")
    try:
        if isinstance(verifiers, VerifierBackendConfig):
            backend = verifiers
        else:
            rollout = check_backend(str(verifiers)) == "rollout"
            backend = VerifierBackendConfig(backend="oracle" if rollout else verifiers)
            if rollout and arm.verifiers:
                arm = dataclasses.replace(arm, verifiers=("rollout",))
        arm_over = {k: v for k, v in overrides.items() if k in _ARM_FIELDS}
        if not arm.verifiers:
            arm_over = {k: v for k, v in arm_over.items() if k not in ("guidance_scale", "guidance_steps")}
        if arm_over:
            arm = dataclasses.replace(arm, **arm_over)
        ver_over = {k: v for k, v in overrides.items() if k in _VERIFIER_FIELDS}
        if ver_over:
            backend = dataclasses.replace(backend, **ver_over)
        cfg = EvalConfig(
            tasks=(task,),
            arms=(arm,),
            policy=policy,
            verifier=backend,
            **{k: v for k, v in overrides.items() if k in _EVAL_FIELDS},
        )
    except (TypeError, ValueError) as e:
        raise ConfigError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    check_tasks(cfg)
    return arm, cfg


def build(
    task: str,
    arm: str | ArmConfig = DEFAULT_ARM,
    policy=None,
    verifiers: str | VerifierBackendConfig = "oracle",
    *,
    out_dir: str | None = None,
    extra_verifiers: Sequence = (),
    **overrides,
) -> Steered:
    """:func:`make`, returning the :class:`Steered` parts (the env, the policy, the task adapter, the verifiers,
    the threshold and the guidance scale with their sources). ``policy`` may also be a loaded ChunkPolicy;
    ``out_dir``: where the verifier calls are saved (the audit log); ``extra_verifiers``: see :func:`build_arm`."""

    loaded = policy if policy is not None and not isinstance(policy, (str, Path)) else None
    arm_cfg, cfg = configure(
        task, arm, None if loaded is not None else (str(policy) if policy else None), verifiers, **overrides
    )
    cfg = dataclasses.replace(cfg, audit=out_dir is not None)
    check_scaling(cfg)
    if loaded is None:  # loads it once to check it: its weights, its inputs, its calibration for these arms
        check_policies(cfg)
    check_vlm(cfg)
    return build_arm(task, arm_cfg, cfg, out_dir=out_dir, policy=loaded, extra_verifiers=extra_verifiers)


def make(
    task: str,
    arm: str | ArmConfig = DEFAULT_ARM,
    policy=None,
    verifiers: str | VerifierBackendConfig = "oracle",
    **overrides,
):
    """The steered env that ``eve-eval --tasks TASK --arms ARM --verifiers VERIFIERS`` runs.

    ``task``: a task id with optional shifts (``"PickCube-v1@qpos0.1"``); ``arm``: a preset arm's name
    (:data:`eve_gym.eval.presets.ARMS`: ``"always_pivot_hold"``, the default, :data:`~eve_gym.eval.presets.DEFAULT_ARM`;
    ``"ensemble"``, both verifiers on its schedule; ``"alg1"``, the paper's Algorithm 1;
    ``"base"``, unsteered) or an ArmConfig; ``policy``: None (the task's shipped checkpoint), a checkpoint name or
    folder, a ``ws://`` url or a loaded ChunkPolicy; ``verifiers``: ``"oracle"``, ``"vlm"``, ``"pixel"`` or
    ``"rollout"`` (:mod:`eve_gym.verifiers.factory`) or a VerifierBackendConfig. The control mode comes from the
    policy's card, the horizon from the task, the guidance scale from the arm or the policy's card, the STAC
    threshold from the policy's calibration; ``overrides`` as in :func:`configure` (e.g. ``num_candidates=8``,
    ``guidance_scale=1.0``, ``vlm_base_url=("http://127.0.0.1:8000/v1",)``). Every bad input raises
    :class:`~eve_gym.eval.preflight.ConfigError` with one line before any env is built.

    Returns:
        The outermost wrapper: ``reset`` / ``step(chunk (B, H, A))`` with ``info["eve"]`` filled.
    """
    return build(task, arm, policy, verifiers, **overrides).env


def describe(env) -> dict[str, Any]:
    """A structural description of a steered env, to compare two stacks without stepping them.

    ``wrappers``: ``[(class, {attribute: value})]`` outermost first, with every attribute that is a plain
    value (number, string, bool, None, or a tuple / list / dict of them); ``verifiers``: each verifier's class
    and plain attributes, its VLM client's (base urls, model, timeout, concurrency, image size); ``policy``:
    its checkpoint folder or url; ``env``: the env id, control mode and horizon.
    """
    out: dict[str, Any] = {"wrappers": [], "verifiers": [], "policy": None}
    w = env
    while w is not env.unwrapped and hasattr(w, "env"):
        out["wrappers"].append((type(w).__name__, _plain(vars(w))))
        for v in getattr(w, "verifiers", None) or []:
            client = getattr(v, "client", None)
            out["verifiers"].append(
                (
                    type(v).__name__,
                    {"name": getattr(v, "name", None), **_plain(vars(v))},
                    _plain(vars(client)) if client is not None else None,
                )
            )
        policy = getattr(w, "policy", None)
        if policy is not None:
            out["policy"] = str(getattr(policy, "checkpoint_dir", None) or getattr(policy, "url", None))
        w = w.env
    base = env.unwrapped
    spec = getattr(base, "spec", None)
    limits = [a["_max_episode_steps"] for _, a in out["wrappers"] if "_max_episode_steps" in a]
    out["env"] = {
        "id": getattr(spec, "id", None),
        "control_mode": getattr(base, "control_mode", None),
        "max_episode_steps": limits[0] if limits else getattr(spec, "max_episode_steps", None),
    }
    return out


_PLAIN = (int, float, str, bool, type(None))


def _is_plain(v) -> bool:
    if isinstance(v, _PLAIN):
        return True
    if isinstance(v, (tuple, list)):
        return all(_is_plain(x) for x in v)
    if isinstance(v, dict):
        return all(isinstance(k, str) and _is_plain(x) for k, x in v.items())
    return False


def _plain(attrs: dict) -> dict:
    return {k: v for k, v in sorted(attrs.items()) if _is_plain(v) and not k.startswith("__")}
