"""Assembles docs/results.md from committed run summaries (docs/results/*), so that every number in it
comes from a file a command wrote. Usage: eve-report results-doc > docs/results.md
"""
from __future__ import annotations

import difflib
import json
import sys
from pathlib import Path

from eve_gym.reporting import headline
from eve_gym.reporting.calibration import format_report
from eve_gym.reporting.report import summary_text
from eve_gym.runs import has_records

#: the committed run folders, relative to the repository root (where ``eve-report`` runs)
RESULTS = Path("docs") / "results"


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


def run_section(folder: Path, title: str, note: str, summary: dict) -> str:
    """A run folder's section: its commands, seeds and commit (manifest.json) and the summary of its records."""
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
    table = summary_text(summary).rstrip()
    out += ["```", "", f"Seeds {seeds[0]}..{seeds[-1]} (episode i uses seed {seeds[0]} + i), git commit "
            f"{commits}.", "", "```", table, "```", ""]
    return "\n".join(out)


def calibration_section(path: Path) -> str:
    cal = json.loads(path.read_text())
    seeds = (f"Calibration seeds {cal['config']['calib_seed']}.., held-out seeds {cal['config']['eval_seed']}.., "
             f"K = {cal['num_candidates']}.")
    return "\n".join([f"### STAC calibration: {cal['task']}", "", "```bash", cal["command"], "```", "", seeds, "",
                      "```", format_report(cal), "```", ""])


def table_command(t: dict) -> str:
    """The ``eve-report tables`` line of a tables.json table of kind arms / grid / shifts."""
    labels = t.get("labels") or {}
    return (f"eve-report tables {t['kind']} " + " ".join(f"docs/results/{f}" for f in t["folders"])
            + " --arms " + " ".join(t["arms"])
            + ("" if not labels else " --label " + " ".join(f"{k}={v}" for k, v in labels.items())))


def render(results: Path = RESULTS, spec_path: Path | None = None) -> str:
    """docs/results.md from the run folders under ``results``: every table from the records (through
    :mod:`eve_gym.reporting.headline` and its spec, between its markers), every note and included page with its
    ``{{ ... }}`` figures read from the records (:func:`eve_gym.reporting.headline.render_template`)."""
    res = Path(results)
    spec = headline.load_spec(spec_path or res / "tables.json")
    records = headline.Records(res)

    def table(name: str) -> str:
        return headline.block(name, headline.render_table(name, spec, records))

    def text(s: str, folder: str | None = None) -> str:
        return headline.render_template(s, records, folder)

    parts = [text((res / "header.md").read_text().rstrip()), "", "## Shipped base policies", "",
             "`python -m eve_gym.policies.cards` (each row's numbers come from that checkpoint's card, written "
             "by `eve-train` at the end of training):", "", table("checkpoints"), ""]
    parts += ["## Intervention triggers", ""]
    for cal in sorted(res.glob("calibration_*.json")):
        parts.append(calibration_section(cal))
    for section in json.loads((res / "sections.json").read_text()):
        note = text(section.get("note", ""), section.get("folder"))
        if "table" in section:  # a table of the spec: across run folders, or the frontier (eve-report frontier)
            t = spec["tables"][section["table"]]
            parts += [f"## {section['heading']}", ""] if section.get("heading") else []
            if t["kind"] in ("arms", "grid", "shifts"):
                parts += [f"### {section['title']}", "", note, "", f"`{table_command(t)}` (from the run sections "
                          "below):", "", table(section["table"]), ""]
            else:
                parts += [note, ""] if note else []
                parts += [table(section["table"]), ""]
                if section.get("image"):
                    parts += [f"![{section['heading']}]({section['image']})", ""]
            continue
        if "include" in section:  # a page written beside the runs (its command blocks are held by tests)
            inc = res / section["include"]
            if inc.is_file():
                parts += [f"## {section['heading']}", ""] if section.get("heading") else []
                parts += [note, ""] if note else []
                parts += [text(inc.read_text().rstrip()), ""]
                if section.get("image"):
                    parts += [f"![{section['heading']}]({section['image']})", ""]
            continue
        folder = res / section["folder"]
        if has_records(folder):
            parts += [f"## {section['heading']}", ""] if section.get("heading") else []
            parts.append(run_section(folder, section["title"], note, records.summary(folder)))
    return "\n".join(parts) + "\n"


def main(results: Path = RESULTS, *, check: bool = False, write: bool = False,
         doc: Path = Path("docs") / "results.md") -> int:
    """``eve-report results-doc``: prints docs/results.md (no flag), rewrites it (``write``), or exits 1 with a
    diff where the committed one disagrees (``check``)."""
    try:
        new = render(results)
    except headline.SpecError as e:
        print(f"eve-report results-doc: error: {e}", file=sys.stderr)
        return 2
    if not (check or write):
        sys.stdout.write(new)
        return 0
    old = doc.read_text(encoding="utf-8") if doc.is_file() else ""
    if new == old:
        return 0
    if write:
        doc.write_text(new, encoding="utf-8")
        print(f"eve-report results-doc: rewrote {doc}", file=sys.stderr)
        return 0
    sys.stdout.writelines(difflib.unified_diff(old.splitlines(True), new.splitlines(True), f"{doc} (committed)",
                                               f"{doc} (from the records)"))
    return 1
