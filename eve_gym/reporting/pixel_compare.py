"""Pairs a `--verifiers pixel` run with an oracle run of the same task and seeds, episode by episode.

Prints, over the episodes the pixel run has finished: success of the base arm and the oracle
`always` arm (from the oracle run) and of the pixel `always` arm, each k/n with its Wilson 95%
interval, the paired difference to base with its exact McNemar p (rescued/lost), the share of
the oracle's gain the pixel verifier reaches, and the legibility of the images it answered (the
pixel run's ``summary.json["legibility"]``).

    eve-report pixel-compare outputs/pixel/PickCube-v1_qpos0.1 docs/results/steering_PickCube-v1_qpos0.1
"""

from __future__ import annotations

import json
from pathlib import Path

from scipy.stats import binomtest

from eve_gym.runs import read_records
from eve_gym.stats import wilson_interval


def _records(folder: str, arm: str) -> dict[int, bool]:
    out = {}
    for r in read_records(folder):  # episodes.jsonl or the committed episodes.jsonl.gz
        if r.get("arm") == arm and not r.get("error"):
            out[int(r["episode_id"])] = bool(r["success_once"])
    return out


def compare(pixel_run: str, oracle_run: str, arm: str = "always") -> None:
    """``eve-report pixel-compare``: prints the paired comparison of a pixel run with its oracle run."""
    pixel = _records(pixel_run, arm)
    base, oracle = _records(oracle_run, "base"), _records(oracle_run, arm)
    eps = sorted(set(pixel) & set(base) & set(oracle))
    if not eps:
        raise SystemExit("no episode is in both runs")
    print(f"{len(eps)} paired episodes (ids {eps[0]}..{eps[-1]})")
    rates = {}
    for name, rec in (("base", base), (f"oracle {arm}", oracle), (f"pixel {arm}", pixel)):
        k = sum(rec[e] for e in eps)
        lo, hi = wilson_interval(k, len(eps))
        rates[name] = k / len(eps)
        line = f"{name:16} {k}/{len(eps)} = {k / len(eps):.2f} [{lo:.2f}, {hi:.2f}]"
        if name != "base":
            rescued = sum(rec[e] and not base[e] for e in eps)
            lost = sum(base[e] and not rec[e] for e in eps)
            pval = binomtest(rescued, rescued + lost, 0.5).pvalue if rescued + lost else 1.0
            line += f"; {rates[name] - rates['base']:+.2f}, McNemar p = {pval:.2g} ({rescued}/{lost})"
        print(line)
    gain = rates[f"oracle {arm}"] - rates["base"]
    if gain > 0:
        print(f"pixel reaches {(rates[f'pixel {arm}'] - rates['base']) / gain:.2f} of the oracle's gain")
    summary = Path(pixel_run, "summary.json")
    legibility = json.loads(summary.read_text()).get("legibility", {}) if summary.is_file() else {}
    for _task, arms in legibility.items():  # what the images it answered carried (summary.json["legibility"])
        for kind, leg in arms.get(arm, {}).items():
            print(
                f"legibility {kind:9} {leg['calls']} calls: end markers >= 20 px apart in "
                f"{leg['frac_separation_ok']:.2f} (mean / min smallest separation "
                f"{leg['mean_min_end_separation_px']:.1f} / {leg['min_min_end_separation_px']:.1f} px), "
                f"named objects in frame {leg['frac_all_named_in_frame']:.3f}, mean shortest path "
                f"{leg['mean_min_path_length_px']:.0f} px, mean min visible {leg['mean_min_visible']:.2f}"
            )
