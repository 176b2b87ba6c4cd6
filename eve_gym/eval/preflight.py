"""Checks an evaluation config before any env is built: every bad input becomes a one-line error.

``eve-eval`` runs :func:`preflight` after parsing its flags; each problem raises
:class:`ConfigError` with one line that names the field (as its flag) and the bad value, and
the command exits with status 2 before an env, a worker or a file exists. Checked, in order:

1. tasks and shifts (``--tasks``): known env ids, shift tokens that parse and apply to the task;
2. the output folder (``--out``): one that already holds results is refused unless
   ``--resume`` or ``--overwrite`` (which removes those results, once every check has passed);
3. the policy (``--policy``, or each task's shipped default) loads (its weights match the SHA-256 in
   its card), observes what the task gives (a pixel policy needs a ``...Pixels-v1`` task), and its
   calibration file (when an arm uses the calibrated STAC threshold) was made for this policy, its
   task and this K; a policy server's declared inputs (``eve/inputs``: cameras, sizes, state, prompt)
   are ones the task gives;
4. a VLM arm's endpoints (``--vlm-base-url``) answer ``GET /v1/models`` and serve ``--vlm-model``.

Counts, weights and sizes are checked by the config dataclasses themselves (``__post_init__``).

Example:
    >>> from eve_gym.eval.config import EvalConfig
    >>> check_tasks(EvalConfig(tasks=("NoSuchTask-v1",)))
    Traceback (most recent call last):
    ...
    eve_gym.eval.preflight.ConfigError: --tasks: unknown task 'NoSuchTask-v1' (env id 'NoSuchTask-v1'); known: ...
"""
from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

from eve_gym.eval.trigger_options import arm_trigger_options
from eve_gym.pixels import PixelLayout
from eve_gym.policies.cards import guidance_scale_of
from eve_gym.policies.configuration import load_config
from eve_gym.policies.factory import CHECKPOINT_DIR, DEFAULTS, default_checkpoint, load_policy
from eve_gym.policies.fields import check_inputs, task_fields
from eve_gym.tasks.registry import TASKS, get_task, is_gym_task, sized_id
from eve_gym.tasks.simpler_ids import PIXEL_IDS, SIMPLER_IDS, pixel_id

__all__ = ["ConfigError", "RESULT_FILES", "check_output", "check_policy_inputs", "check_scaling", "clear_results",
           "check_policies", "check_tasks", "check_vlm", "preflight", "summary_errors", "uses_calibrated_threshold"]

logger = logging.getLogger(__name__)

#: files and folders of a run directory that hold results (``--overwrite`` removes exactly these)
RESULT_FILES = ("manifest.json", "episodes.jsonl", "episodes.jsonl.gz", "summary.json", "summary.txt", "sankey",
                "videos", "verifier_calls")


class ConfigError(ValueError):
    """A bad input, with a one-line message naming the flag and the value."""


def check_tasks(cfg) -> None:
    """Every task id is registered and its shift parses and applies to it."""
    for name in cfg.tasks:
        env_id = name.partition("@")[0]
        try:
            task, shift = get_task(name)
        except KeyError:
            raise ConfigError(f"--tasks: unknown task {name!r} (env id {env_id!r}); known: {sorted(TASKS)}") from None
        except ValueError as e:
            raise ConfigError(f"--tasks: bad shift in {name!r}: {e}") from None
        if "object_scale" in shift:
            try:
                sized_id(task.env_id, shift["object_scale"])
            except (ValueError, KeyError) as e:
                raise ConfigError(f"--tasks: {name!r}: {e}") from None
        if "goal_offset" in shift and task.env_id == "StackCube-v1":
            raise ConfigError(f"--tasks: {name!r}: goal<d> does not apply to StackCube-v1 (its goal is a cube)")


def _has_results(out: Path) -> list[str]:
    return [n for n in RESULT_FILES if (out / n).exists()] if out.is_dir() else []


def check_output(cfg) -> None:
    """Refuses an ``out`` that already holds results unless ``resume`` or ``overwrite``."""
    if cfg.out is None:
        return
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out: {cfg.out!r} exists and is not a folder")
    found = _has_results(out)
    if not found:
        if cfg.resume:
            logger.warning("--resume: %s holds no results yet; starting a new run", cfg.out)
        return
    if cfg.resume:
        return
    if not cfg.overwrite:
        raise ConfigError(f"--out: {cfg.out!r} already holds results ({', '.join(found)}); "
                          "pass --resume to continue that run or --overwrite to replace it")


def clear_results(cfg) -> None:
    """With ``overwrite``: removes the results in ``out`` (:data:`RESULT_FILES`), after every check passed."""
    if not cfg.overwrite or cfg.out is None:
        return
    out = Path(cfg.out)
    found = _has_results(out)
    for n in found:
        p = out / n
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    if found:
        logger.warning("--overwrite: removed %s from %s", ", ".join(found), cfg.out)


def uses_calibrated_threshold(cfg) -> bool:
    """Whether any arm triggers on STAC with the checkpoint's calibrated threshold."""
    return cfg.stac_threshold is None and any("stac" in a.triggers for a in cfg.arms)


def _policy_names(cfg) -> dict[str, list[str]]:
    """policy name -> the tasks evaluated with it."""
    names: dict[str, list[str]] = {}
    for t in cfg.tasks:
        env_id = get_task(t)[0].env_id
        if cfg.policy is not None:
            name = cfg.policy
        else:
            try:
                name = default_checkpoint(env_id)
            except KeyError as e:
                raise ConfigError(f"--tasks: {t!r}: {e.args[0]}; name one with --policy") from None
        names.setdefault(name, []).append(t)
    return names


def _check_calibration(policy, name: str, cfg) -> None:
    folder = getattr(policy, "checkpoint_dir", None)
    path = Path(folder) / "calibration.json" if folder else None
    if path is None or not path.is_file():
        return
    shown = f"{Path(folder).name}/calibration.json"
    try:
        cal = json.loads(path.read_text())
        k = int(cal.get("num_candidates", cfg.num_candidates))
    except (ValueError, TypeError) as e:
        raise ConfigError(f"--policy {name!r}: {shown} does not parse ({e})") from None
    if k != cfg.num_candidates:
        raise ConfigError(f"--num-candidates {cfg.num_candidates}: the STAC threshold in {shown} was calibrated "
                          f"with K={k}; pass --num-candidates {k}, an explicit --stac-threshold, or recalibrate")
    made_for = cal.get("policy")
    if made_for is not None and Path(str(made_for)).name != Path(folder).name:
        raise ConfigError(f"--policy {name!r}: {shown} was made for policy {Path(str(made_for)).name!r}, "
                          "not this one; recalibrate or pass --stac-threshold")
    meta = getattr(policy, "metadata", None)
    env_id = getattr(meta, "env_id", None)
    if cal.get("task") is not None and env_id is not None and cal["task"] != env_id:
        raise ConfigError(f"--policy {name!r}: {shown} was calibrated on {cal['task']!r}, but the policy "
                          f"was trained on {env_id!r}; recalibrate or pass --stac-threshold")


def _check_trigger_options(policy, name: str, cfg) -> None:
    """Each arm's trigger parameters resolve for this policy (e.g. a calibrated dispersion threshold)."""

    for arm in cfg.arms:
        try:
            arm_trigger_options(arm, policy, cfg.num_candidates)
        except ValueError as e:
            raise ConfigError(f"--arms {arm.name}: {e} (policy {name!r})") from None


def _check_dims(policy, name: str, tasks: list[str]) -> None:
    """A policy trained on another task must match the task's observation and action sizes.

    The sizes a task gives are read from its shipped checkpoint's ``config.json`` (no env is built);
    a task without one is not checked here.
    """
    meta, config = getattr(policy, "metadata", None), getattr(policy, "config", None)
    if meta is None or config is None:
        return
    for t in tasks:
        env_id = get_task(t)[0].env_id
        ref_path = CHECKPOINT_DIR / DEFAULTS.get(env_id, "") / "config.json"
        if env_id == meta.env_id or env_id not in DEFAULTS or not ref_path.is_file():
            continue
        ref = load_config(ref_path)
        if ref.control_mode != meta.control_mode:
            continue  # another controller: its own action space, not comparable here
        got = {"observation dim": config.obs_dim_raw, "action dim": meta.action_dim}
        want = {"observation dim": ref.obs_dim_raw, "action dim": ref.action_dim}
        bad = [f"{k} {got[k]} (the task gives {want[k]})" for k in got if got[k] != want[k]]
        if bad:
            raise ConfigError(f"--policy {name!r}: its config.json (trained on {meta.env_id}) has "
                              f"{', '.join(bad)} for task {t!r}")


def check_policy_inputs(policy, name: str, tasks: list[str]) -> None:
    """A policy whose server declares observation fields (``eve/inputs``: images, state, prompt) gets
    them from every task: a key the task's env cannot give is refused in one line naming it."""
    inputs = getattr(policy, "inputs", None)
    if not isinstance(inputs, dict) or not inputs:
        return

    for t in tasks:
        try:
            check_inputs(inputs, task_fields(t), policy.metadata.n_obs_steps)
        except ValueError as e:
            raise ConfigError(f"--policy {name!r} cannot be given its inputs on {t!r}: {e}") from None


def _check_guidance_scale(policy, name: str, cfg) -> None:
    """An arm that takes the policy's guidance scale finds a valid one (a card's ``guidance_scale``)."""
    if not any(a.verifiers and a.guidance_scale is None for a in cfg.arms):
        return

    try:
        guidance_scale_of(policy)
    except ValueError as e:
        raise ConfigError(f"--policy {name!r}: {e}; fix the card or pass --guidance-scale") from None


def _check_observation(policy, name: str, tasks: list[str]) -> None:
    """A pixel policy (``vision.json``) runs only on a task observed as flat pixels (a ``...Pixels-v1`` id).

    Its card names the task it was trained on (``PutCubeOnPlate-v1``); the same task seen through the
    policy camera is the ``Pixels`` id, which the message names.
    """
    layout = getattr(policy, "layout", None)
    if not isinstance(layout, PixelLayout):
        return
    for t in tasks:
        env_id, at, shift = t.partition("@")
        if env_id in PIXEL_IDS:
            continue
        h, w, _ = layout.image_shape
        hint = (f"evaluate it on {pixel_id(env_id) + at + shift!r}, the same task observed through its camera"
                if env_id in SIMPLER_IDS else f"it runs on {list(PIXEL_IDS)}")
        raise ConfigError(f"--policy {name!r} observes flat pixels ({layout.proprio_dim} proprioception + a "
                          f"{h}x{w} image from {layout.camera!r}, {layout.dim} entries), which task {t!r} does not "
                          f"give; {hint}")


def check_policies(cfg) -> None:
    """Each policy the run needs loads, fits its tasks' sizes, and its calibration matches when used."""

    for name, tasks in _policy_names(cfg).items():
        try:
            policy = load_policy(name, accept_modified_weights=getattr(cfg, "accept_modified_weights", False))
        except Exception as e:  # noqa: BLE001 - any load failure is a bad --policy
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise ConfigError(f"--policy {name!r} cannot be loaded (for {', '.join(tasks)}): {msg}") from None
        try:
            _check_dims(policy, name, tasks)
            check_policy_inputs(policy, name, tasks)
            _check_observation(policy, name, tasks)
            if uses_calibrated_threshold(cfg):
                _check_calibration(policy, name, cfg)
            _check_trigger_options(policy, name, cfg)
            _check_guidance_scale(policy, name, cfg)
        finally:
            close = getattr(policy, "close", None)
            if callable(close):
                close()


def _needs_vlm(cfg) -> bool:
    return cfg.verifier.backend == "vlm" and any(a.verifiers for a in cfg.arms)


def check_vlm(cfg, *, timeout_s: float = 10.0) -> None:
    """Each ``vlm_base_url`` answers ``GET /models`` and lists ``vlm_model`` (only when a VLM arm runs)."""
    if not _needs_vlm(cfg):
        return
    import httpx  # noqa: PLC0415  keeps httpx off eve-verify --help

    from eve_gym.verifiers.client import api_key_headers  # noqa: PLC0415  keeps httpx, cv2 off eve-verify --help

    v = cfg.verifier
    for url in v.vlm_base_url:
        root = url.rstrip("/")
        try:
            resp = httpx.get(f"{root}/models", headers=api_key_headers(), timeout=min(timeout_s, v.vlm_timeout_s))
        except httpx.HTTPError as e:
            raise ConfigError(f"--vlm-base-url {url}: unreachable ({type(e).__name__}); start the server "
                              "(docs/vllm.md) or fix the URL") from None
        if resp.status_code != 200:
            raise ConfigError(f"--vlm-base-url {url}: GET /models answered HTTP {resp.status_code}"
                              + (" (check EVE_VLM_API_KEY)" if resp.status_code in (401, 403) else ""))
        try:
            served = [str(m["id"]) for m in resp.json()["data"]]
        except (ValueError, KeyError, TypeError):
            raise ConfigError(f"--vlm-base-url {url}: GET /models is not an OpenAI model list") from None
        if v.vlm_model not in served:
            raise ConfigError(f"--vlm-model {v.vlm_model!r} is not served by {url}; served: {served}")


def check_scaling(cfg) -> None:
    """``--sim-backend``, ``--device`` and ``--num-envs`` that this machine and these tasks can run.

    Without CUDA, ``--sim-backend gpu`` and ``--device cuda`` are refused; ``--num-envs`` > 1 with a
    task whose env cannot batch (a plain Gymnasium task) or an arm that cannot (the rollout verifier
    clones one env's state) is refused. Nothing is built.
    """
    from eve_gym.sim import check_backend  # noqa: PLC0415  keeps gymnasium off eve-verify --help

    try:
        check_backend(cfg.sim_backend, cfg.device, cfg.num_envs)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if cfg.num_envs == 1 and cfg.sim_backend == "cpu":
        return
    flag = f"--num-envs {cfg.num_envs}" if cfg.num_envs > 1 else "--sim-backend gpu"
    for name in cfg.tasks:
        if is_gym_task(name):
            raise ConfigError(f"{flag}: task {name!r} is a plain Gymnasium env, which cannot batch here "
                              "(run it with --num-envs 1 --sim-backend cpu)")
    for arm in cfg.arms:
        if arm.verifiers == ("rollout",):
            raise ConfigError(f"{flag}: arm {arm.name!r} uses the rollout verifier, which replays one env's "
                              "state and cannot batch (run it with --num-envs 1)")


def preflight(cfg, *, check_network: bool = True, load_policies: bool = True) -> None:
    """All checks of the module docstring, cheapest first; raises :class:`ConfigError` on the first problem."""
    check_scaling(cfg)
    check_tasks(cfg)
    check_output(cfg)
    if load_policies:
        check_policies(cfg)
    if check_network:
        check_vlm(cfg)
    clear_results(cfg)  # NOTE: last, so that a run refused for another reason deletes nothing


def summary_errors(summary: dict[str, Any]) -> list[str]:
    """One line per (task, arm) whose every episode errored (nothing there was measured)."""
    lines = []
    for task, arms in summary.get("per_task", {}).items():
        for arm, entry in arms.items():
            s = entry["success"]
            if s.get("errors", 0) and s["n"] == 0:
                first = (entry.get("first_error") or "").splitlines()[:1]
                lines.append(f"every episode of arm {arm!r} on {task} errored ({s['errors']} episodes)"
                             + (f": {first[0]}" if first else ""))
    return lines
