"""``eve-calibrate``: calibrate the trigger thresholds on nominal rollouts and measure every trigger.

1. Calibration (STAC's protocol): ``--calib-episodes`` nominal rollouts of the base policy with K
   candidates per replan; the threshold is the 0.95 empirical quantile (numpy's linear
   interpolation, no conformal correction) over the *successful* episodes of
   * the final cumulative score (``cumulative`` mode, STAC's ``ep_iid_cum``),
   * the per-episode maximum per-replan score (``per_step`` mode, STAC's ``ep_iid_max``), and
   * the per-episode maximum within-replan dispersion of the K candidates (``dispersion``, FIPER-style).
   Beside these (``thresholds``, which eve-eval reads), ``thresholds_conformal`` holds the
   split-conformal thresholds (the ``ceil((n + 1)(1 - alpha))``-th smallest of the same n statistics)
   and ``thresholds_by_rate`` those that alarm at a target fraction of nominal replans.
2. Held-out evaluation on ``--eval-tasks`` (nominal and shifted): per trigger (STAC cumulative,
   STAC per-step, dispersion, progress stall, fixed rate, first n, random, budget, always; the
   threshold triggers also at the conformal and target-rate thresholds) the episode-level TPR
   (failures flagged), TNR, the mean first-alarm replan (0 = the reset's chunk), alarms (= verifier
   calls per verifier) per episode, and the AUROC of the per-episode statistic for failure vs
   success, over the whole episode and over its first ``--early-replans`` replans.

Writes ``<out>/calibration.json`` (strict JSON: a non-finite value is ``null``) and, with
``--write-checkpoint``, ``calibration.json`` beside the checkpoint, which ``eve-eval`` reads.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

__all__ = ["CalibrateConfig", "arm_trigger_options", "calibrate", "load_calibration", "rollout_scores"]

logger = logging.getLogger(__name__)


@dataclass
class CalibrateConfig:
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


def load_calibration(policy) -> tuple[dict | None, str]:
    """The calibration dict of ``policy`` and where it came from (``None, reason`` if there is none).

    A remote policy carries it as ``policy.calibration``; a local checkpoint has ``calibration.json``
    in its folder.
    """
    cal = getattr(policy, "calibration", None)
    if isinstance(cal, dict):
        return cal, f"{getattr(policy, 'url', 'policy')} metadata"
    folder = getattr(policy, "checkpoint_dir", None)
    path = Path(folder) / "calibration.json" if folder else None
    if path is not None and path.is_file():
        return json.loads(path.read_text()), str(path)
    return None, "no calibration.json beside the checkpoint"


def arm_trigger_options(arm, policy, num_candidates: int) -> dict:
    """STACMonitor keyword arguments for an :class:`~eve_gym.eval.config.ArmConfig`'s triggers.

    The "dispersion" trigger's threshold is the calibrated ``thresholds["dispersion"]`` of the
    policy's calibration times ``arm.dispersion_scale``.

    Raises:
        ValueError: when the arm uses "dispersion" and the calibration has no dispersion threshold
            (one line naming the file and the command that adds it).
    """
    opts = {"random_p": arm.random_p, "first_n": arm.first_n, "budget": arm.budget,
            "budget_quantile": arm.budget_quantile, "budget_score": arm.budget_score, "min_gap": arm.min_gap}
    if "dispersion" in arm.triggers:
        cal, source = load_calibration(policy)
        thr = (cal or {}).get("thresholds", {}).get("dispersion")
        if thr is None:
            raise ValueError(f"arm {arm.name!r}: the 'dispersion' trigger needs thresholds['dispersion'] in the "
                             f"calibration ({source}); run `eve-calibrate --task <task> --write-checkpoint`")
        if int(cal.get("num_candidates", num_candidates)) != num_candidates:
            logger.warning("dispersion calibrated at K=%s used with K=%s", cal.get("num_candidates"), num_candidates)
        opts["dispersion_threshold"] = float(thr) * arm.dispersion_scale
    return opts


def rollout_scores(task_name: str, policy, *, episodes: int, seed: int, num_candidates: int) -> list[dict]:
    """Unsteered rollouts; per episode: success, per-replan STAC scores, dispersion and task progress.

    ``scores[t]`` is the STAC score of replan ``t + 1`` (the reset's chunk, replan 0, has none);
    ``dispersion[t]`` and ``progress[t]`` belong to replan ``t`` (``dispersion[0]`` at the reset).
    """
    from eve_gym.stack import make_steered
    from eve_gym.tasks.adapters import make_task_env
    from eve_gym.wrappers import nominal_chunk

    task, env = make_task_env(task_name, policy.metadata.control_mode, render_mode=None)
    env = make_steered(env, policy, task=task, num_candidates=num_candidates, triggers=("never",),
                       track_events=False, seed=seed)
    out = []
    from tqdm import tqdm

    for i in tqdm(range(episodes), desc=f"rollouts {task_name}", leave=False):
        _, info = env.reset(seed=seed + i, options={"reconfigure": True})
        scores, progress = [], [float(task.progress(env.unwrapped)[0])]
        dispersion = [float(info["eve"]["stac"]["dispersion"][0])]
        while True:
            _, _, term, trunc, info = env.step(nominal_chunk(info))
            scores.append(float(info["eve"]["stac"]["score"][0]))
            dispersion.append(float(info["eve"]["stac"]["dispersion"][0]))
            progress.append(float(task.progress(env.unwrapped)[0]))
            if bool(term.any() or trunc.any()):
                break
        out.append({"seed": seed + i, "success": bool(info["eve"]["episode"]["success_once"][0]),
                    "scores": scores, "dispersion": dispersion, "progress": progress})
    env.close()
    return out


def _replan_scores(ep: dict) -> np.ndarray:
    """The STAC score per replan 0..n (NaN at replan 0, the reset, which has no previous replan)."""
    return np.concatenate([[np.nan], np.asarray(ep["scores"], float)])


def _dispersion(ep: dict) -> np.ndarray:
    """The dispersion per replan 0..n (NaN where a recorded episode predates it)."""
    n = len(ep["scores"]) + 1
    d = np.asarray([np.nan if v is None else v for v in ep.get("dispersion") or []], float)
    return d if d.size == n else np.full(n, np.nan)


#: trigger name -> (kind, threshold key). "thr" rules read ``thr[key]``; the suffixes select the
#: threshold set: "" the raw quantile (eve-eval's default), "_conformal" split conformal, "@r" the
#: threshold that alarms at a fraction r of nominal replans.
BASE_TRIGGERS = ("stac_cumulative", "stac_per_step", "dispersion", "progress", "fixed_rate", "first_n", "random",
                 "budget", "always")
TRIGGERS = BASE_TRIGGERS  # the rows of the report's first table (older files hold a subset)
_KEY = {"stac_cumulative": "cumulative", "stac_per_step": "per_step", "dispersion": "dispersion"}


def _alarms(ep: dict, trigger: str, cfg: CalibrateConfig, thr: dict, *, rng: np.random.Generator | None = None
            ) -> np.ndarray:
    """Per-replan alarms (replans 0..n) of one recorded episode, by the pure rules STACMonitor uses.

    ``trigger`` is a name of :data:`BASE_TRIGGERS`; the threshold rules ("stac_cumulative",
    "stac_per_step", "dispersion") read ``thr[key]``, and a missing or non-finite threshold never
    alarms. STAC and fixed-rate alarms cannot come at replan 0; "dispersion", "first_n", "random"
    and "always" can.
    """
    from eve_gym.ops.triggers import budget_trigger, first_n_trigger, progress_stalled

    s = _replan_scores(ep)
    n = len(s)
    idx = np.arange(n)
    if trigger in _KEY:
        t = thr.get(_KEY[trigger])
        if t is None or not np.isfinite(t):
            return np.zeros(n, bool)
        if trigger == "stac_cumulative":
            return (np.cumsum(np.nan_to_num(s, nan=0.0)) >= t) & (idx > 0)
        vals = s if trigger == "stac_per_step" else _dispersion(ep)
        with np.errstate(invalid="ignore"):
            return np.nan_to_num(vals, nan=-np.inf) >= t
    if trigger == "progress":
        prog = torch.tensor(ep["progress"], dtype=torch.float32)
        return np.array([bool(progress_stalled(prog[None, :t + 1], cfg.progress_window,
                                               cfg.progress_min_delta)[0]) for t in range(n)])
    if trigger == "fixed_rate":
        return (idx > 0) & (idx % cfg.fixed_every == 0)
    if trigger == "first_n":
        return first_n_trigger(torch.as_tensor(idx), cfg.first_n).numpy()
    if trigger == "random":
        rng = rng if rng is not None else np.random.default_rng(int(ep.get("seed", 0)))
        return rng.random(n) < cfg.random_p
    if trigger == "budget":
        st = torch.as_tensor(s, dtype=torch.float32)
        used, out = torch.zeros(1, dtype=torch.long), []
        for t in range(n):
            f = budget_trigger(st[t:t + 1], st[None, :t + 1], used, cfg.budget, cfg.budget_quantile)
            used += f.long()
            out.append(bool(f[0]))
        return np.array(out)
    if trigger == "always":
        return np.ones(n, bool)
    raise ValueError(f"unknown trigger {trigger!r}; known: {BASE_TRIGGERS}")


def _statistic(ep: dict, trigger: str, replans: int | None = None) -> float:
    """The per-episode failure score behind a trigger (for AUROC), over replans ``[0, replans)``.

    NaN for the blind schedules (fixed rate, first n, random, always), which have none.
    """
    s = _replan_scores(ep)[:replans]
    if trigger == "stac_cumulative":
        return float(np.nansum(s))
    if trigger in ("stac_per_step", "budget"):
        return float(np.nanmax(s, initial=0.0)) if np.isfinite(s).any() else 0.0
    if trigger == "dispersion":
        d = _dispersion(ep)[:replans]
        return float(np.nanmax(d)) if np.isfinite(d).any() else float("nan")
    if trigger == "progress":
        p = np.asarray(ep["progress"], float)[:replans]
        return float(-(p.max() - p[0]))  # less progress = more suspicious
    return float("nan")


def _auroc(stat: np.ndarray, failed: np.ndarray) -> float:
    from eve_gym.eval.metrics import auroc

    if not np.isfinite(stat).all() or failed.all() or not failed.any():
        return float("nan")
    return float(auroc(stat, failed.astype(int)))


def trigger_report(episodes: list[dict], cfg: CalibrateConfig, thr: dict,
                   thresholds_conformal: dict | None = None, thresholds_by_rate: dict | None = None) -> dict:
    """Episode-level detection quality of every trigger on recorded rollouts (failure = positive).

    Per trigger: ``tpr``, ``tnr``, ``accuracy``, ``alarms_per_episode`` (= calls per verifier),
    ``mean_first_alarm_replan`` over the failures it flagged (replan 0 = the reset's chunk),
    ``auroc`` of the per-episode statistic (NaN for blind schedules, and without both classes) and
    ``auroc_early``, the same statistic over the first ``cfg.early_replans`` replans only (how well
    it separates while the outcome can still be changed). Rows "<trigger>_conformal" and
    "<trigger>@<rate>" repeat the threshold triggers with the conformal and the target-rate thresholds.
    """
    from eve_gym.eval.trigger_calibration import detection_metrics

    failed = np.array([not e["success"] for e in episodes])
    rep = {"episodes": len(episodes), "failures": int(failed.sum()), "early_replans": cfg.early_replans}
    rows = [(t, t, thr) for t in BASE_TRIGGERS]
    for t in _KEY:
        if thresholds_conformal is not None:
            rows.append((f"{t}_conformal", t, thresholds_conformal))
        for rate, tr in (thresholds_by_rate or {}).items():
            rows.append((f"{t}@{rate}", t, tr))
    for name, trig, th in rows:
        # the random schedule is seeded per episode, as STACMonitor's is
        alarms = [_alarms(e, trig, cfg, th, rng=np.random.default_rng([int(e.get("seed", 0)), 13]))
                  for e in episodes]
        flagged = np.array([a.any() for a in alarms])
        det = detection_metrics(flagged, failed)
        first = [int(np.argmax(a)) for a, f in zip(alarms, failed) if f and a.any()]
        stat = np.array([_statistic(e, trig) for e in episodes])
        early = np.array([_statistic(e, trig, cfg.early_replans) for e in episodes])
        rep[name] = {"tpr": det["tpr"], "tnr": det["tnr"], "accuracy": det["accuracy"],
                     "alarms_per_episode": float(np.mean([a.sum() for a in alarms])),
                     "mean_first_alarm_replan": float(np.mean(first)) if first else float("nan"),
                     "auroc": _auroc(stat, failed), "auroc_early": _auroc(early, failed)}
    return rep


def calibration_statistics(episodes: list[dict]) -> dict[str, dict[str, list[float]]]:
    """Per threshold key: ``episode`` (one statistic per episode: the final cumulative score, the
    maximum per-replan score, the maximum dispersion) and ``replan`` (every replan's value, for
    target alarm rates), over ``episodes`` (pass the successful nominal ones)."""
    out: dict[str, dict[str, list[float]]] = {k: {"episode": [], "replan": []} for k in ("cumulative", "per_step",
                                                                                          "dispersion")}
    for e in episodes:
        s = np.asarray(e["scores"], float)
        cum = np.cumsum(np.nan_to_num(s, nan=0.0))
        out["cumulative"]["episode"].append(float(cum[-1]) if cum.size else 0.0)
        out["cumulative"]["replan"] += cum.tolist()
        out["per_step"]["episode"].append(float(np.nanmax(s)) if np.isfinite(s).any() else 0.0)
        out["per_step"]["replan"] += s[np.isfinite(s)].tolist()
        d = _dispersion(e)
        if np.isfinite(d).any():
            out["dispersion"]["episode"].append(float(np.nanmax(d)))
            out["dispersion"]["replan"] += d[np.isfinite(d)].tolist()
    return out


def thresholds_from(stats: dict, cfg: CalibrateConfig) -> tuple[dict, dict, dict]:
    """(raw quantile, split-conformal, per-target-rate) thresholds from :func:`calibration_statistics`.

    Raw: ``np.quantile(episode statistics, cfg.quantile)`` (STAC's protocol). Conformal: the
    ``ceil((n + 1)(1 - cfg.conformal_alpha))``-th smallest episode statistic (None where n is too
    small). Rate r: the ``1 - r`` quantile of every nominal replan's value, so that a nominal
    episode alarms at about a fraction r of its replans (for "cumulative": once past it, every
    later replan alarms, so r is the fraction of replans past the threshold).
    """
    from eve_gym.eval.trigger_calibration import alarm_rate_threshold, calibrate_threshold, conformal_threshold

    raw, conf, by_rate = {}, {}, {f"{r:g}": {} for r in cfg.target_rates}
    for key, st in stats.items():
        if not st["episode"]:
            continue
        raw[key] = calibrate_threshold(st["episode"], cfg.quantile)
        c = conformal_threshold(st["episode"], cfg.conformal_alpha)
        conf[key] = c if np.isfinite(c) else None
        for r in cfg.target_rates:
            by_rate[f"{r:g}"][key] = alarm_rate_threshold(st["replan"], r)
    return raw, conf, by_rate


def calibrate(cfg: CalibrateConfig) -> dict:
    from eve_gym.eval.records import _dumps
    from eve_gym.policies.factory import default_checkpoint, load_policy
    from eve_gym.tasks.adapters import get_task

    torch.set_num_threads(cfg.torch_threads)
    task, _ = get_task(cfg.task)
    policy = load_policy(cfg.policy or default_checkpoint(task.env_id))
    calib = rollout_scores(cfg.task, policy, episodes=cfg.calib_episodes, seed=cfg.calib_seed,
                           num_candidates=cfg.num_candidates)
    ok = [e for e in calib if e["success"]]
    if not ok:
        raise RuntimeError(f"no successful calibration episode out of {len(calib)}: cannot calibrate")
    thr, conf, by_rate = thresholds_from(calibration_statistics(ok), cfg)
    # the checkpoint's folder name, never an absolute path of this machine
    ckpt = getattr(policy, "checkpoint_dir", None)
    result = {"task": cfg.task, "policy": Path(ckpt).name if ckpt else cfg.policy,
              "num_candidates": cfg.num_candidates, "quantile": cfg.quantile, "thresholds": thr,
              "conformal_alpha": cfg.conformal_alpha, "thresholds_conformal": conf,
              "thresholds_by_rate": by_rate,
              "gamma": None, "action_dims": "all but the gripper",
              "dispersion": "trace of the K candidates' covariance on the executed rows (gripper excluded); "
                            "threshold = quantile of the successful episodes' maximum",
              "calibration": {"episodes": len(calib), "successes": len(ok), "seed": cfg.calib_seed,
                              "per_step_median": float(np.nanmedian(np.concatenate([e["scores"] for e in ok]))),
                              "dispersion_median": float(np.nanmedian(np.concatenate([_dispersion(e) for e in ok])))},
              "config": dataclasses.asdict(cfg), "command": "eve-calibrate " + " ".join(sys.argv[1:]),
              "held_out": {}}
    for name in cfg.eval_tasks:
        eps = rollout_scores(name, policy, episodes=cfg.eval_episodes, seed=cfg.eval_seed,
                             num_candidates=cfg.num_candidates)
        result["held_out"][name] = trigger_report(eps, cfg, thr, conf, by_rate)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    text = _dumps(result, indent=2)
    (out / "calibration.json").write_text(text)
    if cfg.write_checkpoint and getattr(policy, "checkpoint_dir", None):
        (Path(policy.checkpoint_dir) / "calibration.json").write_text(text)
    return result
