"""Markdown tables across eve-eval run folders, from their ``summary.json`` (or their records, ``summaries``).

    eve-report tables shifts FOLDER... [--arms base ceiling]   # rows: task and shift variant
    eve-report tables arms FOLDER... --arms base pivot ...     # rows: arm; columns: task
    eve-report tables grid FOLDER... [--arms base ceiling]     # rows: shift; columns: env and arm

When a task and arm appear in several folders, the first folder named wins (name the base-arm sweep
first). ``shifts``: a non-base arm's cell also gives the base arm's k/n on the same episodes of the
same run (its paired reference). ``arms``: each cell is k/n, rate, the paired difference to
``base`` and its exact McNemar p.
"""
from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path


def parse_labels(items: list[str]) -> dict[str, dict[str, str]]:
    """``--label`` values: ``["steering_X:ensemble=alg1", "a=b"]`` -> ``{"steering_X": {"ensemble": "alg1"}, "": {"a":
    "b"}}`` (folder name, "" = every folder -> {recorded arm name: the name to show})."""
    out: dict[str, dict[str, str]] = {}
    for item in items:
        scope, _, rename = item.rpartition(":")
        recorded, sep, shown = rename.partition("=")
        if not sep or not recorded or not shown:
            raise SystemExit(f"--label wants [FOLDER:]RECORDED=SHOWN, got {item!r}")
        out.setdefault(scope, {})[recorded] = shown
    return out


def folder_labels(labels: dict[str, dict[str, str]] | None, folder: Path | str) -> dict[str, str]:
    """The renames that apply in ``folder``: those for every folder, then those for this one."""
    labels = labels or {}
    return {**labels.get("", {}), **labels.get(Path(folder).name, {})}


def read_summary(folder: Path | str) -> dict:
    """A run folder's committed ``summary.json``."""
    return json.loads((Path(folder) / "summary.json").read_text())


#: folder -> its summary (:func:`read_summary`, or :func:`eve_gym.reporting.report.summarize` of its records)
Summaries = Callable[[Path], dict]


def collect(folders: list[Path], labels: dict[str, dict[str, str]] | None = None,
            summaries: Summaries = read_summary) -> dict[tuple[str, str], dict]:
    """(task, arm) -> that arm's summary row (success, paired, cost) from the first of ``folders`` that has it.

    ``labels`` (:func:`parse_labels`) renames recorded arms (``ensemble`` -> ``alg1``), so a renamed arm and one
    recorded under the new name fill the same row."""
    best: dict[tuple[str, str], dict] = {}
    for folder in folders:
        names = folder_labels(labels, folder)
        summary = summaries(Path(folder))
        for task, arms in summary["per_task"].items():
            for recorded, row in arms.items():
                arm = names.get(recorded, recorded)
                n = row["success"]["n"]
                if n and (task, arm) not in best:
                    base = arms.get("base", {}).get("success")
                    best[(task, arm)] = {**row, "paired_base": base if arm != "base" else None}
    return best


def _rate(s: dict) -> str:
    return f"{s['k']}/{s['n']} = {s['rate']:.2f} [{s['ci_low']:.2f}, {s['ci_high']:.2f}]"


def _success_cell(row: dict | None, *, missing: str, interval: bool = True) -> str:
    """k/n = rate (with the Wilson interval), then the paired base's k/n for a non-base arm."""
    if not row:
        return missing
    s = row["success"]
    out = _rate(s) if interval else f"{s['k']}/{s['n']} = {s['rate']:.2f}"
    if row.get("paired_base"):
        out += f" (base {row['paired_base']['k']}/{row['paired_base']['n']})"
    return out


def shift_table(folders: list[Path], arms: list[str], summaries: Summaries = read_summary) -> str:
    best = collect(folders, summaries=summaries)

    def order(t: str):  # task; nominal first; then shift kind and level (numerically)
        env_id, _, shift = t.partition("@")
        return env_id, *_shift_order(shift)

    lines = ["| task | shift | " + " | ".join(arms) + " |", "|---|---|" + "---|" * len(arms)]
    for t in sorted({t for t, _ in best}, key=order):
        env_id, _, shift = t.partition("@")
        cells = [_success_cell(best.get((t, a)), missing="not run") for a in arms]
        lines.append(f"| {env_id} | {shift or 'nominal'} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _shift_order(shift: str):
    m = re.match(r"^([a-z]+)(-?[0-9.]+)", shift)
    return (shift != "", m.group(1), float(m.group(2)), shift) if m else (shift != "", shift, 0.0, shift)


def grid_table(folders: list[Path], arms: list[str], summaries: Summaries = read_summary) -> str:
    """Compact: one row per shift variant, one column per (env, arm) that has data; cells k/n = rate."""
    best = collect(folders, summaries=summaries)
    envs = sorted({t.partition("@")[0] for t, _ in best})
    cols = [(e, a) for e in envs for a in arms if any(t.partition("@")[0] == e and b == a for t, b in best)]
    shifts = sorted({t.partition("@")[2] for t, _ in best}, key=_shift_order)

    def cell(env: str, arm: str, shift: str) -> str:
        return _success_cell(best.get((f"{env}@{shift}" if shift else env, arm)), missing="—", interval=False)

    lines = ["| shift | " + " | ".join(f"{e} {a}" for e, a in cols) + " |", "|---|" + "---|" * len(cols)]
    for sh in shifts:
        lines.append(f"| {sh or 'nominal'} | " + " | ".join(cell(e, a, sh) for e, a in cols) + " |")
    return "\n".join(lines)


def arm_table(folders: list[Path], arms: list[str], tasks: list[str] | None = None,
              labels: dict[str, dict[str, str]] | None = None, summaries: Summaries = read_summary) -> str:
    """``labels`` (:func:`parse_labels`): the name a row shows for a recorded arm (``ensemble=alg1``: folders
    recorded before 2026-12-16, when the STAC-triggered ensemble was named ``ensemble``)."""
    best = collect(folders, labels, summaries)
    shown = {k: v for names in (labels or {}).values() for k, v in names.items()}
    arms = list(dict.fromkeys(shown.get(a, a) for a in arms))
    tasks = tasks or sorted({t for t, _ in best})

    def cell(row: dict | None) -> str:
        if not row:
            return "not run"
        out = _rate(row["success"])
        p = row.get("paired")
        if p:
            out += f"; {p['diff']:+.2f}, p = {p['p_value']:.2g} ({p['rescued']}/{p['lost']}, {p['n_pairs']} pairs)"
        out += f"; {row['cost']['interventions']:.1f} interv/ep"
        return out

    lines = ["| arm | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for a in arms:
        if not any((t, a) in best for t in tasks):
            continue  # an arm that no folder ran
        lines.append(f"| `{a}` | " + " | ".join(cell(best.get((t, a))) for t in tasks) + " |")
    return "\n".join(lines)

