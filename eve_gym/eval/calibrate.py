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

3. FIPER (``--fiper``; Römer et al. 2025, :mod:`eve_gym.ops.fiper`): the calibration rollouts also record,
   per replan, the action-chunk entropy (``info["eve"]["stac"]["ace"]``) and the policy's observation
   embedding (``encode_obs`` of ``info["eve"]["chunk"]["obs_history"]``). **Deviation from FIPER**: FIPER fits
   the RND predictor on the policy's training observations, which the shipped checkpoints do not ship; here
   the successful calibration episodes are split in two halves (seeded by ``fiper_seed``): the predictor is
   fitted on every replan's embedding of one half, and the two split-conformal thresholds (ACE, RND novelty;
   :func:`eve_gym.eval.trigger_calibration.fiper_thresholds`, ``alpha = conformal_alpha``, each over the
   episode's largest ``fiper_window``-replan mean) are set on the other half, which the predictor never saw.
   Writes ``<out>/fiper.json`` (thresholds, window, alpha, seeds, the RND's sizes and ``in_dim``, the split,
   the held-out "fiper" rows) and ``<out>/fiper_rnd.safetensors`` (the predictor; the target is rebuilt from
   its seed), and with ``--write-checkpoint`` these two files beside the checkpoint, never
   ``calibration.json`` (its STAC thresholds are held by committed results). The held-out report gains the
   rows "fiper" (both scores), "fiper_ace" and "fiper_novelty" (each score alone, with the AUROC of the
   episode's largest windowed score).
"""
from __future__ import annotations

import dataclasses
import logging
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from tqdm import tqdm

from eve_gym.eval.build import build_arm
from eve_gym.eval.config import ArmConfig, CalibrateConfig, EvalConfig
from eve_gym.eval.trigger_calibration import (
    alarm_rate_threshold,
    calibrate_threshold,
    conformal_threshold,
    detection_metrics,
    fiper_thresholds,
)
from eve_gym.eval.trigger_options import FIPER_FILE, FIPER_RND_FILE, observation_embedding
from eve_gym.metrics import auroc
from eve_gym.ops.fiper import fit_rnd, rnd_networks, rnd_score, windowed_mean
from eve_gym.ops.triggers import budget_trigger, first_n_trigger, progress_stalled
from eve_gym.policies.factory import default_checkpoint, load_policy
from eve_gym.runs import _dumps
from eve_gym.tasks.registry import get_task
from eve_gym.wrappers import nominal_chunk

__all__ = ["CalibrateConfig", "calibrate", "fiper_scores", "fit_fiper", "rollout_scores"]

#: the held-out report's FIPER rows: both scores (the trigger), and each score alone
FIPER_ROWS = ("fiper", "fiper_ace", "fiper_novelty")
#: the name of the unsteered arm the calibration rollouts are built as (:func:`rollout_scores`)
NOMINAL_ARM = "nominal"

logger = logging.getLogger(__name__)


def rollout_scores(task_name: str, policy, *, episodes: int, seed: int, num_candidates: int,
                   embed: Callable[[torch.Tensor], torch.Tensor] | None = None) -> list[dict]:
    """Unsteered rollouts; per episode: success, per-replan STAC scores, dispersion, ACE and task progress.

    ``scores[t]`` is the STAC score of replan ``t + 1`` (the reset's chunk, replan 0, has none);
    ``dispersion[t]``, ``ace[t]`` and ``progress[t]`` belong to replan ``t`` (``dispersion[0]`` at the reset).
    With ``embed`` (:func:`~eve_gym.eval.trigger_options.observation_embedding`), ``embeddings`` (T, E) holds
    each replan's observation embedding, of the history its candidates were sampled from (what STACMonitor
    scores the novelty of). The stack is the unsteered one of :func:`eve_gym.eval.build.build_arm`.
    """
    # the unsteered stack, through the one builder: no trigger, no verifier, the STAC threshold unused (0), the
    # env without events and with the task's own sensors and no render mode (what calibration has always run)
    arm = ArmConfig(NOMINAL_ARM, triggers=("never",), mode="cumulative", every=4)
    cfg = EvalConfig(tasks=(task_name,), arms=(arm,), seed=seed, num_candidates=num_candidates, stac_threshold=0.0)
    steered = build_arm(task_name, arm, cfg, policy=policy, env_kwargs={"render_mode": None}, track_events=False)
    task, env = steered.task, steered.env
    out = []

    for i in tqdm(range(episodes), desc=f"rollouts {task_name}", leave=False):
        _, info = env.reset(seed=seed + i, options={"reconfigure": True})
        scores, progress = [], [float(task.progress(env.unwrapped)[0])]
        dispersion, ace = [float(info["eve"]["stac"]["dispersion"][0])], [float(info["eve"]["stac"]["ace"][0])]
        emb = [embed(info["eve"]["chunk"]["obs_history"])[0]] if embed is not None else None
        while True:
            _, _, term, trunc, info = env.step(nominal_chunk(info))
            scores.append(float(info["eve"]["stac"]["score"][0]))
            dispersion.append(float(info["eve"]["stac"]["dispersion"][0]))
            ace.append(float(info["eve"]["stac"]["ace"][0]))
            if emb is not None:
                emb.append(embed(info["eve"]["chunk"]["obs_history"])[0])
            progress.append(float(task.progress(env.unwrapped)[0]))
            if bool(term.any() or trunc.any()):
                break
        ep = {"seed": seed + i, "success": bool(info["eve"]["episode"]["success_once"][0]),
              "scores": scores, "dispersion": dispersion, "ace": ace, "progress": progress}
        if emb is not None:
            ep["embeddings"] = torch.stack(emb)
        out.append(ep)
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
    if trigger in FIPER_ROWS:
        return _fiper_alarms(ep, trigger, thr.get("fiper"), n)
    raise ValueError(f"unknown trigger {trigger!r}; known: {BASE_TRIGGERS}")


def _fiper_alarms(ep: dict, trigger: str, fiper: dict | None, n: int) -> np.ndarray:
    """FIPER's per-replan alarms on a recorded episode (:func:`fiper_scores` added its windowed scores):
    "fiper" both windowed scores at or above their thresholds (:func:`eve_gym.ops.fiper.fiper_alarm`),
    "fiper_ace" / "fiper_novelty" one of them; a missing threshold never alarms."""
    thr = (fiper or {}).get("thresholds") or {}
    if "ace_windowed" not in ep or any(thr.get(k) is None for k in ("ace", "novelty")):
        return np.zeros(n, bool)
    with np.errstate(invalid="ignore"):
        a = np.nan_to_num(np.asarray(ep["ace_windowed"], float), nan=-np.inf) >= float(thr["ace"])
        r = np.nan_to_num(np.asarray(ep["novelty_windowed"], float), nan=-np.inf) >= float(thr["novelty"])
    return {"fiper": a & r, "fiper_ace": a, "fiper_novelty": r}[trigger]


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
    if trigger in ("fiper_ace", "fiper_novelty") and f"{trigger[6:]}_windowed" in ep:
        w = np.asarray(ep[f"{trigger[6:]}_windowed"], float)[:replans]
        return float(np.nanmax(w)) if np.isfinite(w).any() else float("nan")
    return float("nan")  # "fiper" too: two scores, no one statistic


def _auroc(stat: np.ndarray, failed: np.ndarray) -> float:
    if not np.isfinite(stat).all() or failed.all() or not failed.any():
        return float("nan")
    return float(auroc(stat, failed.astype(int)))


def trigger_report(episodes: list[dict], cfg: CalibrateConfig, thr: dict,
                   thresholds_conformal: dict | None = None, thresholds_by_rate: dict | None = None,
                   fiper: dict | None = None) -> dict:
    """Episode-level detection quality of every trigger on recorded rollouts (failure = positive).

    Per trigger: ``tpr``, ``tnr``, ``accuracy``, ``alarms_per_episode`` (= calls per verifier),
    ``mean_first_alarm_replan`` over the failures it flagged (replan 0 = the reset's chunk),
    ``auroc`` of the per-episode statistic (NaN for blind schedules, and without both classes) and
    ``auroc_early``, the same statistic over the first ``cfg.early_replans`` replans only (how well
    it separates while the outcome can still be changed). Rows "<trigger>_conformal" and
    "<trigger>@<rate>" repeat the threshold triggers with the conformal and the target-rate thresholds.
    With ``fiper`` (:func:`fit_fiper`'s dict; the episodes scored by :func:`fiper_scores`), the rows of
    :data:`FIPER_ROWS` follow.
    """

    failed = np.array([not e["success"] for e in episodes])
    rep = {"episodes": len(episodes), "failures": int(failed.sum()), "early_replans": cfg.early_replans}
    rows = [(t, t, thr) for t in BASE_TRIGGERS]
    for t in _KEY:
        if thresholds_conformal is not None:
            rows.append((f"{t}_conformal", t, thresholds_conformal))
        for rate, tr in (thresholds_by_rate or {}).items():
            rows.append((f"{t}@{rate}", t, tr))
    if fiper is not None:
        rows += [(t, t, {"fiper": fiper}) for t in FIPER_ROWS]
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


def fiper_scores(ep: dict, target: torch.nn.Module, predictor: torch.nn.Module, window: int) -> dict:
    """Adds to a recorded episode (with ``embeddings``) its per-replan RND ``novelty`` and the windowed means
    ``ace_windowed`` / ``novelty_windowed`` the alarm compares (:func:`eve_gym.ops.fiper.windowed_mean`)."""

    ep["novelty"] = rnd_score(target, predictor, ep["embeddings"]).tolist()
    for key in ("ace", "novelty"):
        h = torch.as_tensor([float(v) for v in ep[key]], dtype=torch.float32)[None]
        ep[f"{key}_windowed"] = [float(windowed_mean(h[:, : t + 1], window)[0]) for t in range(h.shape[1])]
    return ep


def fit_fiper(episodes: list[dict], cfg: CalibrateConfig) -> tuple[dict, torch.nn.Module, torch.nn.Module]:
    """FIPER's calibration on successful nominal episodes (recorded with embeddings): fit, then thresholds.

    The episodes are split in two by a permutation seeded with ``cfg.fiper_seed``: the RND predictor is fitted
    on every replan's embedding of the first ``n // 2`` (our stand-in for FIPER's training observations,
    which the checkpoints do not ship), and :func:`eve_gym.eval.trigger_calibration.fiper_thresholds` sets
    the two split-conformal thresholds on the other ``n - n // 2`` (``alpha = cfg.conformal_alpha``), whose
    novelty the predictor has not been fitted on.

    Returns:
        (the fiper.json dict, the RND target, the fitted predictor). A threshold that n is too small for is
        ``inf`` (written as null).

    Raises:
        ValueError: with fewer than 2 episodes.
    """

    n = len(episodes)
    if n < 2:
        raise ValueError(f"FIPER needs >= 2 successful calibration episodes (one half fits the RND predictor, the "
                         f"other sets the thresholds), got {n}: raise --calib-episodes")
    order = np.random.default_rng(cfg.fiper_seed).permutation(n)
    fit, held = [episodes[i] for i in sorted(order[: n // 2])], [episodes[i] for i in sorted(order[n // 2:])]
    emb = torch.cat([e["embeddings"] for e in fit])
    hidden, out_dim, lr = 64, 32, 1e-3
    target, predictor = rnd_networks(emb.shape[1], hidden=hidden, out_dim=out_dim, seed=cfg.fiper_seed)
    losses = fit_rnd(target, predictor, emb, steps=cfg.fiper_fit_steps, lr=lr, seed=cfg.fiper_seed)
    predictor.requires_grad_(False)
    for e in held:
        fiper_scores(e, target, predictor, cfg.fiper_window)
    thr = fiper_thresholds([e["ace"] for e in held], [e["novelty"] for e in held], window=cfg.fiper_window,
                           alpha=cfg.conformal_alpha)
    out = {"thresholds": {"ace": thr["ace"], "novelty": thr["rnd"]}, "window": cfg.fiper_window,
           "alpha": cfg.conformal_alpha, "num_candidates": cfg.num_candidates,
           "rnd": {"seed": cfg.fiper_seed, "in_dim": int(emb.shape[1]), "hidden": hidden, "out_dim": out_dim,
                   "fit_steps": cfg.fiper_fit_steps, "lr": lr, "fit_replans": int(emb.shape[0]),
                   "final_loss": losses[-1]},
           "split": {"seed": cfg.fiper_seed, "fit_episode_seeds": [int(e["seed"]) for e in fit],
                     "threshold_episode_seeds": [int(e["seed"]) for e in held]},
           "scores": "ace: Kozachenko-Leonenko entropy (nats) of the K candidates on the executed rows, gripper "
                     "excluded; novelty: RND error on the policy's encode_obs embedding; each averaged over the "
                     "last `window` replans; threshold: split conformal over the threshold half's episode maxima",
           "deviation": "FIPER fits the RND on the policy's training observations; here on one half of the "
                        "successful nominal calibration episodes (the checkpoints do not ship their data)"}
    return out, target, predictor


def _write_fiper(folder: Path, fiper: dict, predictor: torch.nn.Module) -> None:
    (folder / FIPER_FILE).write_text(_dumps(fiper, indent=2))
    save_file({k: v.detach().contiguous() for k, v in predictor.state_dict().items()}, str(folder / FIPER_RND_FILE))


def calibrate(cfg: CalibrateConfig) -> dict:
    torch.set_num_threads(cfg.torch_threads)
    task, _ = get_task(cfg.task)
    policy = load_policy(cfg.policy or default_checkpoint(task.env_id))
    embed = observation_embedding(policy) if cfg.fiper else None  # a policy without one fails before any rollout
    calib = rollout_scores(cfg.task, policy, episodes=cfg.calib_episodes, seed=cfg.calib_seed,
                           num_candidates=cfg.num_candidates, embed=embed)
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
    fiper = predictor = None
    if cfg.fiper:
        fiper, target, predictor = fit_fiper(ok, cfg)
        fiper.update({"task": cfg.task, "policy": result["policy"], "command": result["command"],
                      "calibration": {"episodes": len(calib), "successes": len(ok), "seed": cfg.calib_seed},
                      "held_out": {}})
        result["fiper"] = fiper
    for name in cfg.eval_tasks:
        eps = rollout_scores(name, policy, episodes=cfg.eval_episodes, seed=cfg.eval_seed,
                             num_candidates=cfg.num_candidates, embed=embed)
        if fiper is not None:
            for e in eps:
                fiper_scores(e, target, predictor, cfg.fiper_window)
        result["held_out"][name] = trigger_report(eps, cfg, thr, conf, by_rate, fiper=fiper)
        if fiper is not None:
            fiper["held_out"][name] = {t: result["held_out"][name][t] for t in FIPER_ROWS}
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    text = _dumps(result, indent=2)
    (out / "calibration.json").write_text(text)
    if fiper is not None:
        _write_fiper(out, fiper, predictor)
    if cfg.write_checkpoint and getattr(policy, "checkpoint_dir", None):
        if fiper is not None:  # FIPER's files only: calibration.json's STAC thresholds stay as they are
            _write_fiper(Path(policy.checkpoint_dir), fiper, predictor)
        else:
            (Path(policy.checkpoint_dir) / "calibration.json").write_text(text)
    return result
