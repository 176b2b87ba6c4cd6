"""The text of an ``eve-calibrate`` result (``calibration_*.json``): what eve-calibrate prints and docs/results.md
shows (:mod:`eve_gym.eval.calibrate` computes it)."""

from __future__ import annotations

__all__ = ["format_report"]


def _num(x) -> float:
    return float("nan") if x is None else float(x)


def format_report(result: dict) -> str:
    """The thresholds and, per held-out task, one row per trigger (older calibration files too)."""
    thr = result["thresholds"]
    lines = [
        f"thresholds (q={result['quantile']}, K={result['num_candidates']}): "
        + ", ".join(f"{k} {_num(v):.4f}" for k, v in thr.items())
    ]
    if result.get("thresholds_conformal") is not None:
        lines.append(
            f"conformal (alpha={result.get('conformal_alpha')}): "
            + ", ".join(f"{k} {_num(v):.4f}" for k, v in result["thresholds_conformal"].items())
        )
    for rate, tr in (result.get("thresholds_by_rate") or {}).items():
        lines.append(f"alarm rate {rate}: " + ", ".join(f"{k} {_num(v):.4f}" for k, v in tr.items()))
    fip = result.get("fiper")
    if fip is not None:
        lines.append(
            f"fiper (alpha={fip['alpha']}, window={fip['window']}, thresholds on "
            f"{len(fip['split']['threshold_episode_seeds'])} episodes, RND fitted on "
            f"{len(fip['split']['fit_episode_seeds'])}): "
            + ", ".join(f"{k} {_num(v):.4f}" for k, v in fip["thresholds"].items())
        )
    for name, rep in result["held_out"].items():
        lines.append(f"\n{name}: {rep['episodes']} episodes, {rep['failures']} failures")
        early = rep.get("early_replans")
        head = f"  {'trigger':26} {'TPR':>6} {'TNR':>6} {'AUROC':>6}"
        head += f" {'AUROC<' + str(early):>8}" if early is not None else ""
        lines.append(head + f" {'alarms/ep':>9} {'1st alarm':>9}")
        for t, r in rep.items():
            if not isinstance(r, dict):
                continue
            row = f"  {t:26} {_num(r['tpr']):6.2f} {_num(r['tnr']):6.2f} {_num(r['auroc']):6.2f}"
            row += f" {_num(r.get('auroc_early')):8.2f}" if early is not None else ""
            lines.append(row + f" {_num(r['alarms_per_episode']):9.2f} {_num(r['mean_first_alarm_replan']):9.1f}")
    return "\n".join(lines)
