"""Markdown table of success per task and shift variant (and per arm, e.g. base and the oracle
best-of-K ``ceiling``) from the ``summary.json`` of one or more eve-eval run folders.

Usage: python scripts/shift_table.py docs/results/shifts_PickCube-v1 docs/results/ceilings_PickCube-v1 \
           [--arms base ceiling]

When a task and arm appear in several folders, the one with the most episodes is shown; a non-base
arm's cell also gives the base arm's k/n on the same episodes of the same run (the paired reference).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def collect(folders: list[Path]) -> dict[tuple[str, str], dict]:
    """(task, arm) -> success dict (k, n, rate, ci_low, ci_high), the largest n across ``folders``."""
    best: dict[tuple[str, str], dict] = {}
    for folder in folders:
        summary = json.loads((folder / "summary.json").read_text())
        for task, arms in summary["per_task"].items():
            for arm, row in arms.items():
                s = row["success"]
                if s["n"] and ((task, arm) not in best or s["n"] > best[(task, arm)]["n"]):
                    base = arms.get("base", {}).get("success")
                    best[(task, arm)] = {**s, "paired_base": base if arm != "base" else None}
    return best


def cell(s: dict | None) -> str:
    if not s:
        return "not run"
    out = f"{s['k']}/{s['n']} = {s['rate']:.2f} [{s['ci_low']:.2f}, {s['ci_high']:.2f}]"
    if s.get("paired_base"):  # the base arm on the same episodes (and K) as this arm
        out += f" (base {s['paired_base']['k']}/{s['paired_base']['n']})"
    return out


def table(folders: list[Path], arms: list[str]) -> str:
    best = collect(folders)
    tasks = sorted({t for t, _ in best}, key=lambda t: (t.partition("@")[0], t.partition("@")[2] != "",
                                                         t.partition("@")[2]))
    lines = ["| task | shift | " + " | ".join(arms) + " |", "|---|---|" + "---|" * len(arms)]
    for t in tasks:
        env_id, _, shift = t.partition("@")
        lines.append(f"| {env_id} | {shift or 'nominal'} | " + " | ".join(cell(best.get((t, a))) for a in arms) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--arms", nargs="+", default=["base"])
    args = ap.parse_args()
    print(table(args.folders, args.arms))


if __name__ == "__main__":
    main()
