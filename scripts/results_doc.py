"""Assembles docs/results.md from committed run summaries (docs/results/*), so that every number in it
comes from a file a command wrote. Usage: python scripts/results_doc.py > docs/results.md
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RES = ROOT / "docs" / "results"
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))


def command(manifest: dict) -> list[str]:
    cmds = [" ".join(manifest.get("argv") or [manifest.get("command", "?")])]
    cmds += [" ".join(r["argv"]) for r in manifest.get("resumed", [])]
    return cmds


def merged_commands(man: dict) -> tuple[list[str], list[dict]]:
    """(commands, the run manifests) of a merge, depth first: a merged input's own inputs and merge come first."""
    cmds: list[str] = []
    runs: list[dict] = []
    for m in man["merged_from"]:
        inner = m.get("manifest")
        if not inner:
            continue
        if "merged_from" in inner:
            c, r = merged_commands(inner)
            cmds, runs = cmds + c, runs + r
        else:
            cmds += command(inner)
            runs.append(inner)
    cmds.append("eve-eval merge " + " ".join(m["path"] for m in man["merged_from"]) + " --out <folder>")
    return cmds, runs


def run_section(folder: Path, title: str, note: str = "") -> str:
    man = json.loads((folder / "manifest.json").read_text())
    out = [f"### {title}", ""]
    if note:
        out += [note, ""]
    if "merged_from" in man:  # an `eve-eval merge` of several runs: each input's commands, then the merge
        cmds, runs = merged_commands(man)
        out += ["Commands (each input run, then `eve-eval merge` of them, the first record of an episode kept; "
                f"{man['merge_stats']['duplicates']} duplicates, {man['merge_stats']['conflicts']} conflicts "
                "in the last merge):", "", "```bash"]
        out += cmds
        seeds = sorted({s for m in runs for s in (m.get("seeds") or [])})
        commits = ", ".join(dict.fromkeys(f"`{str(m.get('git_commit'))[:10]}`" for m in runs))
    else:
        out += ["Commands (in this order, same output folder; `--resume` adds arms on the same seeds):", "",
                "```bash"]
        out += command(man)
        seeds = man.get("seeds") or []
        commits = f"`{str(man.get('git_commit'))[:10]}`"
    table = (folder / "summary.txt").read_text().rstrip()
    out += ["```", "", f"Seeds {seeds[0]}..{seeds[-1]} (episode i uses seed {seeds[0]} + i), git commit "
            f"{commits}.", "", "```", table, "```", ""]
    return "\n".join(out)


def calibration_section(path: Path) -> str:
    from eve_gym.eval.calibrate import format_report

    cal = json.loads(path.read_text())
    seeds = (f"Calibration seeds {cal['config']['calib_seed']}.., held-out seeds {cal['config']['eval_seed']}.., "
             f"K = {cal['num_candidates']}.")
    return "\n".join([f"### STAC calibration: {cal['task']}", "", "```bash", cal["command"], "```", "", seeds, "",
                      "```", format_report(cal), "```", ""])


if __name__ == "__main__":
    from eve_gym.policies.cards import checkpoint_table

    parts = [(RES / "header.md").read_text().rstrip(), "", "## Shipped base policies", "",
             "`python -m eve_gym.policies.cards` (each row's numbers come from that checkpoint's card, written "
             "by `eve-train` at the end of training):", "", checkpoint_table(), ""]
    parts += ["## Intervention triggers", ""]
    for cal in sorted(RES.glob("calibration_*.json")):
        parts.append(calibration_section(cal))
    from tables import arm_table, grid_table, shift_table

    renderers = {"shifts": shift_table, "grid": grid_table, "arms": arm_table}

    for spec in json.loads((RES / "sections.json").read_text()):
        if "table" in spec:  # a table across run folders (scripts/tables.py)
            t = spec["table"]
            folders = [RES / f for f in t["folders"] if (RES / f / "summary.json").is_file()]
            if not folders:
                continue
            labels = t.get("labels") or {}
            render = renderers[t["kind"]](folders, t["arms"], **({"labels": {"": labels}} if labels else {}))
            cmd = (f"python scripts/tables.py {t['kind']} " + " ".join(f"docs/results/{f}" for f in t["folders"])
                   + " --arms " + " ".join(t["arms"])
                   + ("" if not labels else " --label " + " ".join(f"{k}={v}" for k, v in labels.items())))
            parts += [f"## {spec['heading']}", ""] if spec.get("heading") else []
            parts += [f"### {spec['title']}", "", spec.get("note", ""), "", f"`{cmd}` (from the run sections below):",
                      "", render, ""]
            continue
        if "include" in spec:  # a table written by another script (e.g. scripts/frontier.py), with its figure
            inc = RES / spec["include"]
            if inc.is_file():
                parts += [f"## {spec['heading']}", ""] if spec.get("heading") else []
                parts += [spec.get("note", ""), ""] if spec.get("note") else []
                parts += [inc.read_text().rstrip(), ""]
                if spec.get("image"):
                    parts += [f"![{spec['heading']}]({spec['image']})", ""]
            continue
        folder = RES / spec["folder"]
        if (folder / "summary.txt").is_file():
            parts += [f"## {spec['heading']}", ""] if spec.get("heading") else []
            parts.append(run_section(folder, spec["title"], spec.get("note", "")))
    print("\n".join(parts))
