"""Aggregates of an evaluation run: success with Wilson intervals, paired tests, costs, tables.

:func:`summarize` turns episode records (:mod:`eve_gym.runs`) into ``summary.json``;
:func:`format_table` and :func:`failure_mode_table` render it for a terminal; :func:`write_report`
writes both and the Sankey diagrams of :mod:`eve_gym.reporting.sankey`.

Conventions:

* Success is ``success_once``. A crashed episode (``error`` set) measured nothing: it is left out
  of k/n and of the paired statistics (the pair is dropped; costs keep it), and counted under
  ``errors``; an arm whose every episode crashed has ``n = 0`` (``eve-eval`` then exits non-zero).
* An episode's outcome label is its ``failure_label``, or ``"error"`` when it crashed.
* Steered arms are paired with the base arm on ``episode_id`` (the same seed in both arms);
  episodes without a partner in the other arm are left out of the paired statistics.
* Records repeated under one ``(arm, task, episode_id)`` are counted once (the first; a warning
  is logged): use :func:`eve_gym.runs.merge_runs` to de-duplicate runs explicitly.

``summary.json`` layout (strict JSON: an undefined float is ``null``)::

    {"base_arm": str, "confidence": 0.95, "num_records": int, "tasks": [str], "arms": [str],
     "per_task": {task: {arm: {
        "success":  {k, n, rate, ci_low, ci_high, success_at_end_rate, mean_length, errors},
        "first_error": str | null,  "faults": {kind: count} (summed record ``faults``),
        "paired":   {diff, p_value, rescued, lost, n_pairs, base_rate, rate} | null (base arm),
        "failure_modes": {label: count},
        "cost": {triggers, interventions, verifier_calls, abstentions, fallbacks, diverged
                 (means per episode), wall_s (mean), total_s_p50, total_s_p90,
                 latency_mean: {sample_s, ..., total_s}},
        "trigger_quality": {auroc_stac_max, auroc_stac_cum, n_stac_max, n_stac_cum, errors}}}},
     "faults": {kind: count} (over the whole run)}

Example:
    >>> from eve_gym.runs import make_record
    >>> records = [make_record(arm=arm, task="T", episode_id=i, seed=i, success_once=ok)
    ...            for arm, oks in (("base", [0, 0, 1, 1]), ("eve", [1, 1, 1, 0]))
    ...            for i, ok in enumerate(map(bool, oks))]
    >>> s = summarize(records)
    >>> s["per_task"]["T"]["eve"]["success"]["k"], s["per_task"]["T"]["eve"]["paired"]["rescued"]
    (3, 2)
    >>> print(format_table(s).splitlines()[0])  # doctest: +NORMALIZE_WHITESPACE
    task | arm | k/n | rate | Wilson 95% | Δ vs base | McNemar p | rescued/lost | interv/ep | calls/ep | s/ep
"""

from __future__ import annotations

import importlib.util
import logging
import math
import os
import re
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from eve_gym.metrics import auroc, mcnemar_exact, percentiles, summarize_arm
from eve_gym.reporting import sankey  # plotly and matplotlib are imported only when drawing
from eve_gym.reporting.outcomes import ERROR_LABEL, is_success, label_is_success, label_order, outcome_label
from eve_gym.runs import COST_FIELDS, LATENCY_FIELDS, EpisodeRecord, RunDirectory, record_key

__all__ = [
    "COST_FIELDS",
    "ERROR_LABEL",
    "MIN_POWERED_N",
    "failure_mode_table",
    "format_table",
    "is_success",
    "label_is_success",
    "label_order",
    "outcome_label",
    "summarize",
    "write_report",
]

logger = logging.getLogger(__name__)

MIN_POWERED_N = 75
"""Below this many episodes per arm the table warns that the comparison is under-powered."""



def _group(records: Iterable[EpisodeRecord]) -> dict[str, dict[str, dict[int, EpisodeRecord]]]:
    """``{task: {arm: {episode_id: record}}}`` in first-seen order, the first of any duplicate kept."""
    grouped: dict[str, dict[str, dict[int, EpisodeRecord]]] = {}
    arms_seen: list[str] = []
    for record in records:
        task, arm, eid = str(record["task"]), str(record["arm"]), int(record["episode_id"])
        if arm not in arms_seen:
            arms_seen.append(arm)
        by_id = grouped.setdefault(task, {}).setdefault(arm, {})
        if eid in by_id:
            logger.warning("duplicate record %s; counting the first only", record_key(record))
            continue
        by_id[eid] = record
    # NOTE: arms within a task follow the global first-seen order, so every task lists arms alike.
    return {
        task: {arm: by_arm[arm] for arm in arms_seen if arm in by_arm} for task, by_arm in grouped.items()
    }


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def _ran(eps: list[EpisodeRecord]) -> list[EpisodeRecord]:
    """The episodes that ran to their end (no ``error``): the only ones that measured anything."""
    return [r for r in eps if not r.get("error")]


def _faults(eps: Iterable[EpisodeRecord]) -> dict[str, int]:
    total: dict[str, int] = {}
    for r in eps:
        for kind, n in (r.get("faults") or {}).items():
            total[kind] = total.get(kind, 0) + int(n)
    return dict(sorted(total.items()))


def _success_stats(all_eps: list[EpisodeRecord], confidence: float) -> dict[str, Any]:
    eps = _ran(all_eps)
    stats: dict[str, Any] = dict(summarize_arm([is_success(r) for r in eps], confidence))
    stats["success_at_end_rate"] = _mean(
        [float(bool(r["success_at_end"]) and not r.get("error")) for r in eps]
    )
    stats["mean_length"] = _mean([float(r["length"]) for r in eps])
    stats["errors"] = len(all_eps) - len(eps)
    return stats


def _paired_stats(base: dict[int, EpisodeRecord], arm: dict[int, EpisodeRecord]) -> dict[str, Any]:
    ids = [i for i in arm if i in base and not arm[i].get("error") and not base[i].get("error")]
    mismatched = [i for i in ids if int(base[i]["seed"]) != int(arm[i]["seed"])]
    if mismatched:
        logger.warning("paired episodes %s have different seeds in the two arms", mismatched[:10])
    b = [is_success(base[i]) for i in ids]
    s = [is_success(arm[i]) for i in ids]
    test = mcnemar_exact(b, s)
    n = len(ids)
    base_rate = sum(b) / n if n else float("nan")
    rate = sum(s) / n if n else float("nan")
    return {
        "diff": rate - base_rate,
        "p_value": test["p_value"],
        "rescued": test["rescued"],
        "lost": test["lost"],
        "n_pairs": test["n_pairs"],
        "base_rate": base_rate,
        "rate": rate,
        "seed_mismatches": len(mismatched),
    }


def _failure_modes(eps: list[EpisodeRecord]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for r in eps:
        label = outcome_label(r)
        counts[label] = counts.get(label, 0) + 1
    return {label: counts[label] for label in label_order(counts)}


def _cost(eps: list[EpisodeRecord]) -> dict[str, Any]:
    cost: dict[str, Any] = {name: _mean([float(r[name]) for r in eps]) for name in COST_FIELDS}  # type: ignore[literal-required]
    cost["wall_s"] = _mean([float(r["wall_s"]) for r in eps])
    totals = percentiles([float(r["latency"]["total_s"]) for r in eps], qs=(50, 90))
    cost["total_s_p50"], cost["total_s_p90"] = totals["p50"], totals["p90"]
    cost["latency_mean"] = {
        name: _mean([float(r["latency"].get(name, 0.0)) for r in eps]) for name in LATENCY_FIELDS
    }
    return cost


def _trigger_quality(eps: list[EpisodeRecord]) -> dict[str, Any]:
    """AUROC of the STAC scores for failure (positive) against success.

    Crashed episodes and non-finite scores are left out, so each score has its own count.
    """
    quality: dict[str, Any] = {}
    ran = [r for r in eps if not r.get("error")]
    for name in ("stac_max", "stac_cum"):
        scored = [r for r in ran if math.isfinite(float(r[name]))]  # type: ignore[literal-required]
        quality[f"auroc_{name}"] = (
            auroc(
                [float(r[name]) for r in scored],  # type: ignore[literal-required]
                [not is_success(r) for r in scored],
            )
            if scored
            else float("nan")
        )
        quality[f"n_{name}"] = len(scored)
    quality["errors"] = len(eps) - len(ran)
    return quality


def summarize(
    records: Iterable[EpisodeRecord], *, base_arm: str = "base", confidence: float = 0.95
) -> dict[str, Any]:
    """Aggregates per task and arm (layout in the module docstring); JSON-serialisable (NaN = undefined).

    Args:
        records: episode records of any number of tasks and arms.
        base_arm: the unsteered arm every other arm is paired with; a task without it has no
            paired statistics (``paired`` is null for every arm).
        confidence: level of the Wilson intervals.

    Returns:
        The summary dict; tasks and arms in first-seen order.
    """
    records = list(records)
    grouped = _group(records)
    arms: list[str] = list(dict.fromkeys(str(r["arm"]) for r in records))
    per_task: dict[str, dict[str, Any]] = {}
    for task, by_arm in grouped.items():
        base = by_arm.get(base_arm)
        if base is None:
            logger.warning("task %s has no %r arm; no paired statistics", task, base_arm)
        per_task[task] = {}
        for arm, by_id in by_arm.items():
            eps = list(by_id.values())
            per_task[task][arm] = {
                "success": _success_stats(eps, confidence),
                "first_error": next((str(r["error"]) for r in eps if r.get("error")), None),
                "paired": _paired_stats(base, by_id) if base is not None and arm != base_arm else None,
                "failure_modes": _failure_modes(eps),
                "cost": _cost(eps),  # NOTE: what the run spent, crashed episodes included
                "trigger_quality": _trigger_quality(eps),
                "faults": _faults(eps),
            }
    return {
        "base_arm": base_arm,
        "confidence": confidence,
        "num_records": len(records),
        "tasks": list(grouped),
        "arms": arms,
        "per_task": per_task,
        "faults": _faults(r for by_arm in grouped.values() for by_id in by_arm.values() for r in by_id.values()),
    }


def _f(value: float, spec: str) -> str:
    return "—" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def _p(value: float) -> str:
    if value is None or math.isnan(value):
        return "—"
    return f"{value:.2e}" if value < 1e-3 else f"{value:.4f}"


def _render(header: Sequence[str], rows: list[list[str]], right: set[int]) -> list[str]:
    """Columns padded to their widest cell, ``|``-separated; ``right`` are right-aligned columns."""
    widths = [
        max(len(header[j]), *(len(row[j]) for row in rows)) if rows else len(header[j])
        for j in range(len(header))
    ]

    def line(cells: Sequence[str]) -> str:
        return " | ".join(
            c.rjust(w) if j in right else c.ljust(w) for j, (c, w) in enumerate(zip(cells, widths))
        ).rstrip()

    out = [line(header), "-+-".join("-" * w for w in widths)]
    out += [line(row) for row in rows]
    return out


def format_table(summary: dict[str, Any]) -> str:
    """A plain-text table, one row per (task, arm), columns padded so they line up.

    Columns: task | arm | k/n | rate | Wilson interval | Δ vs base | McNemar p | rescued/lost |
    interventions/ep | calls/ep (verifier calls) | s/ep (mean wall seconds). The paired columns are
    "—" for the base arm. A last line warns "under-powered: n < 75 per arm" when any arm has fewer
    than ``MIN_POWERED_N`` episodes.
    """
    level = f"{100 * summary.get('confidence', 0.95):g}%"
    header = [
        "task",
        "arm",
        "k/n",
        "rate",
        f"Wilson {level}",
        "Δ vs base",
        "McNemar p",
        "rescued/lost",
        "interv/ep",
        "calls/ep",
        "s/ep",
    ]
    rows: list[list[str]] = []
    min_n = None
    for task in summary["tasks"]:
        for arm, entry in summary["per_task"][task].items():
            s, p, c = entry["success"], entry["paired"], entry["cost"]
            min_n = s["n"] if min_n is None else min(min_n, s["n"])
            rows.append(
                [
                    task,
                    arm,
                    f"{s['k']}/{s['n']}" + (f" (+{s['errors']} errored)" if s.get("errors") else ""),
                    _f(s["rate"], ".3f"),
                    f"[{s['ci_low']:.3f}, {s['ci_high']:.3f}]",
                    _f(p["diff"], "+.3f") if p else "—",
                    _p(p["p_value"]) if p else "—",
                    f"{p['rescued']}/{p['lost']}" if p else "—",
                    _f(c["interventions"], ".2f"),
                    _f(c["verifier_calls"], ".2f"),
                    _f(c["wall_s"], ".1f"),
                ]
            )
    lines = _render(header, rows, right={2, 3, 5, 6, 7, 8, 9, 10})
    if min_n is not None and min_n < MIN_POWERED_N:
        lines.append(f"WARNING: under-powered: n < {MIN_POWERED_N} per arm (smallest n = {min_n})")
    return "\n".join(lines)


def failure_mode_table(summary: dict[str, Any]) -> str:
    """Outcome-label counts, one block per task: a row per label, a column per arm.

    Labels are in :func:`label_order` of their totals over the task's arms; a last row gives n.
    """
    blocks = []
    for task in summary["tasks"]:
        entries = summary["per_task"][task]
        arms = list(entries)
        totals: dict[str, int] = {}
        for arm in arms:
            for label, count in entries[arm]["failure_modes"].items():
                totals[label] = totals.get(label, 0) + count
        labels = label_order(totals)
        rows = [
            [label, *(str(entries[arm]["failure_modes"].get(label, 0)) for arm in arms)] for label in labels
        ]
        rows.append(["total", *(str(sum(entries[arm]["failure_modes"].values())) for arm in arms)])
        blocks.append(
            "\n".join([f"task: {task}", *_render(["label", *arms], rows, right=set(range(1, len(arms) + 1)))])
        )
    return "\n\n".join(blocks)


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "unnamed"


def summary_text(summary: dict[str, Any]) -> str:
    """A run's ``summary.txt``: :func:`format_table`, a blank line, :func:`failure_mode_table`."""
    return format_table(summary) + "\n\n" + failure_mode_table(summary) + "\n"


def write_report(
    out_dir: str | os.PathLike[str],
    records: Iterable[EpisodeRecord] | None = None,
    *,
    base_arm: str = "base",
) -> dict[str, Any]:
    """Writes ``summary.json``, ``summary.txt`` and the Sankey diagrams of a run, and returns the summary.

    Files, under ``out_dir``:

    * ``summary.json``: :func:`summarize` (layout in the module docstring), plus ``legibility``:
      task -> arm -> verifier -> what its prompt images carried
      (:func:`eve_gym.verifiers.legibility.legibility_by_arm`; arms with image calls only).
    * ``summary.txt``: :func:`format_table`, a blank line, :func:`failure_mode_table`.
    * ``sankey/<task>__<base_arm>_to_<arm>.html`` and ``.png``: the outcome labels of each paired
      episode under the base arm and under each steered arm (:mod:`eve_gym.reporting.sankey`); only for
      tasks that have the base arm.

    Args:
        out_dir: the run directory.
        records: the records to summarise; read from ``out_dir/episodes.jsonl`` when None.
        base_arm: the unsteered arm.
    """

    run = RunDirectory(out_dir)
    records = run.read_records() if records is None else list(records)
    summary = summarize(records, base_arm=base_arm)
    from eve_gym.verifiers.legibility import legibility_by_arm  # noqa: PLC0415  keeps torch, httpx off eve-report --help; per-arm prompt-image legibility (audit logs)

    summary["legibility"] = legibility_by_arm(run.out_dir, summary["tasks"])
    run.write_summary(summary)
    (run.out_dir / "summary.txt").write_text(summary_text(summary), encoding="utf-8")
    for task in summary["tasks"]:
        arms = summary["per_task"][task]
        if base_arm not in arms:
            continue
        for arm in arms:
            if arm == base_arm:
                continue
            counts = sankey.sankey_counts(records, task, base_arm, arm)
            stem = run.out_dir / "sankey" / f"{_safe_name(task)}__{_safe_name(base_arm)}_to_{_safe_name(arm)}"
            stem.parent.mkdir(parents=True, exist_ok=True)
            title = f"{task}: {base_arm} → {arm} (n = {sum(counts.values())} paired episodes)"
            # NOTE: not stem.with_suffix(): task names such as "PickCube-v1@qpos0.2" contain dots
            html, png = stem.parent / f"{stem.name}.html", stem.parent / f"{stem.name}.png"
            if importlib.util.find_spec("plotly") is not None:
                sankey.write_sankey_html(counts, html, title, from_arm=base_arm, to_arm=arm)
            else:  # an optional part: pip install "eve_gym[report]"
                logger.warning("plotly is not installed (pip install 'eve_gym[report]'): no Sankey HTML %s", html)
            sankey.write_sankey_png(counts, png, title, from_arm=base_arm, to_arm=arm)
    logger.info("wrote the report of %d records to %s", len(records), run.out_dir)
    return summary
