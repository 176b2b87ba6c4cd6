"""``eve-calibrate``: calibrate the STAC threshold on nominal rollouts and measure every trigger.

1. Calibration (STAC's protocol): ``--calib-episodes`` nominal rollouts of the base policy with K
   candidates per replan; the threshold is the 0.95 empirical quantile (numpy's linear
   interpolation, no conformal correction) over the *successful* episodes of
   * the final cumulative score (``cumulative`` mode, STAC's ``ep_iid_cum``), and
   * the per-episode maximum per-replan score (``per_step`` mode, STAC's ``ep_iid_max``).
2. Held-out evaluation on ``--eval-tasks`` (nominal and shifted): per trigger (STAC cumulative,
   STAC per-step, progress stall, fixed rate, always) the episode-level TPR (failures flagged),
   TNR, the first-alarm replan, alarms (= verifier calls per verifier) per episode, and the AUROC
   of the per-episode statistic for failure vs success.

Writes ``<out>/calibration.json`` and, with ``--write-checkpoint``, ``calibration.json`` beside the
checkpoint, which ``eve-eval`` reads.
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

__all__ = ["CalibrateConfig", "arm_trigger_options", "calibrate", "load_calibration", "main", "rollout_scores"]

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
            "budget_quantile": arm.budget_quantile, "budget_score": arm.budget_score}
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
    """Unsteered rollouts; per episode: success, per-replan STAC scores and task progress."""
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
        while True:
            _, _, term, trunc, info = env.step(nominal_chunk(info))
            scores.append(float(info["eve"]["stac"]["score"][0]))
            progress.append(float(task.progress(env.unwrapped)[0]))
            if bool(term.any() or trunc.any()):
                break
        out.append({"seed": seed + i, "success": bool(info["eve"]["episode"]["success_once"][0]),
                    "scores": scores, "progress": progress})
    env.close()
    return out


def _alarms(ep: dict, trigger: str, cfg: CalibrateConfig, thr: dict) -> np.ndarray:
    """Per-replan alarms of one recorded episode, by the same pure rules the STACMonitor uses."""
    from eve_gym.ops.triggers import progress_stalled

    s = np.nan_to_num(np.asarray(ep["scores"], float), nan=0.0)
    n = len(s)
    if trigger == "stac_cumulative":
        return np.cumsum(s) >= thr["cumulative"]
    if trigger == "stac_per_step":
        return s >= thr["per_step"]
    if trigger == "progress":
        prog = torch.tensor(ep["progress"][1:], dtype=torch.float32)
        return np.array([bool(progress_stalled(prog[None, :t + 1], cfg.progress_window,
                                               cfg.progress_min_delta)[0]) for t in range(n)])
    if trigger == "fixed_rate":
        return (np.arange(1, n + 1) % cfg.fixed_every) == 0
    return np.ones(n, bool)  # always


def _statistic(ep: dict, trigger: str) -> float:
    s = np.nan_to_num(np.asarray(ep["scores"], float), nan=0.0)
    if trigger == "stac_cumulative":
        return float(s.sum())
    if trigger == "stac_per_step":
        return float(s.max(initial=0.0))
    if trigger == "progress":
        p = np.asarray(ep["progress"])
        return float(-(p.max() - p[0]))  # less progress = more suspicious
    return float("nan")


TRIGGERS = ("stac_cumulative", "stac_per_step", "progress", "fixed_rate", "always")


def trigger_report(episodes: list[dict], cfg: CalibrateConfig, thr: dict) -> dict:
    from eve_gym.eval.metrics import auroc
    from eve_gym.ops.triggers import detection_metrics

    failed = np.array([not e["success"] for e in episodes])
    rep = {"episodes": len(episodes), "failures": int(failed.sum())}
    for trig in TRIGGERS:
        alarms = [_alarms(e, trig, cfg, thr) for e in episodes]
        flagged = np.array([a.any() for a in alarms])
        det = detection_metrics(flagged, failed)
        first = [int(np.argmax(a)) for a, f in zip(alarms, failed) if f and a.any()]
        stat = np.array([_statistic(e, trig) for e in episodes])
        rep[trig] = {"tpr": det["tpr"], "tnr": det["tnr"], "accuracy": det["accuracy"],
                     "alarms_per_episode": float(np.mean([a.sum() for a in alarms])),
                     "mean_first_alarm_replan": float(np.mean(first)) if first else float("nan"),
                     "auroc": float(auroc(stat, failed.astype(int))) if np.isfinite(stat).all() else float("nan")}
    return rep


def calibrate(cfg: CalibrateConfig) -> dict:
    from eve_gym.ops.triggers import calibrate_threshold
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
    cum = [float(np.nansum(e["scores"])) for e in ok]
    mx = [float(np.nanmax(e["scores"])) if len(e["scores"]) else 0.0 for e in ok]
    thr = {"cumulative": calibrate_threshold(cum, cfg.quantile), "per_step": calibrate_threshold(mx, cfg.quantile)}
    # the checkpoint's folder name, never an absolute path of this machine
    ckpt = getattr(policy, "checkpoint_dir", None)
    result = {"task": cfg.task, "policy": Path(ckpt).name if ckpt else cfg.policy,
              "num_candidates": cfg.num_candidates, "quantile": cfg.quantile, "thresholds": thr,
              "gamma": None, "action_dims": "all but the gripper",
              "calibration": {"episodes": len(calib), "successes": len(ok), "seed": cfg.calib_seed,
                              "per_step_median": float(np.nanmedian(np.concatenate([e["scores"] for e in ok])))},
              "config": dataclasses.asdict(cfg), "command": "eve-calibrate " + " ".join(sys.argv[1:]),
              "held_out": {}}
    for name in cfg.eval_tasks:
        eps = rollout_scores(name, policy, episodes=cfg.eval_episodes, seed=cfg.eval_seed,
                             num_candidates=cfg.num_candidates)
        result["held_out"][name] = trigger_report(eps, cfg, thr)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(result, indent=2)
    (out / "calibration.json").write_text(text)
    if cfg.write_checkpoint and getattr(policy, "checkpoint_dir", None):
        (Path(policy.checkpoint_dir) / "calibration.json").write_text(text)
    return result


def format_report(result: dict) -> str:
    lines = [f"thresholds (q={result['quantile']}, K={result['num_candidates']}): "
             f"cumulative {result['thresholds']['cumulative']:.4f}, per_step {result['thresholds']['per_step']:.4f}"]
    for name, rep in result["held_out"].items():
        lines.append(f"\n{name}: {rep['episodes']} episodes, {rep['failures']} failures")
        lines.append(f"  {'trigger':16} {'TPR':>6} {'TNR':>6} {'AUROC':>6} {'alarms/ep':>9} {'1st alarm':>9}")
        for t in TRIGGERS:
            r = rep[t]
            lines.append(f"  {t:16} {r['tpr']:6.2f} {r['tnr']:6.2f} {r['auroc']:6.2f} "
                         f"{r['alarms_per_episode']:9.2f} {r['mean_first_alarm_replan']:9.1f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    import tyro

    logging.basicConfig(level=logging.WARNING)
    cfg = tyro.cli(CalibrateConfig, args=argv)
    print(format_report(calibrate(cfg)))


if __name__ == "__main__":
    main()
