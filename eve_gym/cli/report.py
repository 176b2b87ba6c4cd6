"""``eve-report``: the tables, documents and diagnoses published from eve-eval run folders.

    eve-report headline [--check | --write]            # README.md / docs/results.md headline tables (tables.json)
    eve-report results-doc [--check | --write]         # docs/results.md from docs/results/
    eve-report tables {shifts,arms,grid} FOLDER... [--arms ...] [--tasks ...] [--label [FOLDER:]RECORDED=SHOWN ...]
    eve-report frontier FOLDER... [--out DIR] [--base base] [--full always] [--arms ...] [--no-plots] [--label ...]
    eve-report diagnose-phases RUN... [--base base] [--base-from RUN0] [--eps 1e-6] [--json out.json]
    eve-report legibility-agreement FOLDER... [--out DIR]
    eve-report pixel-compare PIXEL_RUN ORACLE_RUN [--arm always]
    eve-report compare RUN_A RUN_B [--arms ...]         # field-by-field agreement of two folders' records
    eve-report html DIR... [--base-arm base] [--page-size 25]   # report.html (also `eve-eval report`)
    eve-report matched-random FOLDER ARM [--task T] [--rows 8]  # a triggered arm's same-kind random control

Run from the repository root: the documents' paths (docs/results/...) are relative to it. Each subcommand's
work is a function of :mod:`eve_gym.reporting`; this module only parses the command line.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from eve_gym.eval.presets import ARMS
from eve_gym.reporting import (
    compare_records,
    diagnose_phases,
    frontier,
    headline,
    html_report,
    legibility_agreement,
    pixel_compare,
    results_doc,
    tables,
)
from eve_gym.runs import RunDirectory, has_records

__all__ = ["main"]

LABEL_HELP = (
    "show a recorded arm under another name, in one folder (its name) or in all, e.g. "
    "steering_PickCube-v1_qpos0.1:ensemble=alg1 (folders recorded before 2026-12-16, when the STAC-triggered "
    "ensemble was named ensemble)"
)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="eve-report", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("headline", help="the headline tables of README.md and docs/results.md, from tables.json")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true", help="exit 1 with a diff where a document disagrees")
    mode.add_argument("--write", action="store_true", help="rewrite the tables between the markers in place")
    p.add_argument("--spec", type=Path, default=headline.SPEC, help="which folder and arm fills which cell")
    p.add_argument("--results", type=Path, default=headline.RESULTS, help="the run folders the spec names")
    p.add_argument("--docs", type=Path, nargs="*", default=list(headline.DOCUMENTS), help="documents with markers")

    p = sub.add_parser("results-doc", help="docs/results.md from the committed run folders (prints it)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true", help="exit 1 with a diff where docs/results.md disagrees")
    mode.add_argument("--write", action="store_true", help="rewrite docs/results.md")
    p.add_argument("--results", type=Path, default=results_doc.RESULTS)

    p = sub.add_parser("tables", help="a Markdown table across run folders, from their summary.json")
    p.add_argument("kind", choices=["shifts", "arms", "grid"])
    p.add_argument("folders", nargs="+", type=Path)
    p.add_argument("--arms", nargs="+", default=["base"])
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--label", nargs="*", default=[], metavar="[FOLDER:]RECORDED=SHOWN", help=LABEL_HELP)

    p = sub.add_parser("frontier", help="success gain against verifier calls, one point per arm")
    p.add_argument("folders", nargs="+", type=Path)
    p.add_argument("--out", type=Path, default=Path("outputs/frontier"))
    p.add_argument("--base", default="base")
    p.add_argument("--full", default="always", help="the every-replan arm whose gain and calls are the 100 %%")
    p.add_argument("--arms", nargs="*", default=None, help="only these arms (base and --full are kept)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--label", nargs="*", default=[], metavar="[FOLDER:]RECORDED=SHOWN", help=LABEL_HELP)

    p = sub.add_parser("diagnose-phases", help="rescued / lost by oracle phase, each arm paired with the base arm")
    p.add_argument("run", nargs="+", help="run folders (their episodes.jsonl are read together)")
    p.add_argument("--base", default="base")
    p.add_argument(
        "--base-from",
        default=None,
        help="take the base arm's records from this run folder (e.g. for a --sampling run of steered arms only: "
        "its base arm is the shipped one)",
    )
    p.add_argument("--eps", type=float, default=1e-6, help="z_nominal above this changed the chunk")
    p.add_argument("--json", default=None)

    p = sub.add_parser("legibility-agreement", help="pixel verifier's agreement with the oracle by legibility")
    p.add_argument("folders", nargs="+", type=Path, help="output folders of eve-eval legibility-run --pixel")
    p.add_argument("--out", type=Path, default=None, help="write legibility_agreement.{md,json,png} here")

    p = sub.add_parser("pixel-compare", help="a --verifiers pixel run against its oracle run, episode by episode")
    p.add_argument("pixel_run")
    p.add_argument("oracle_run")
    p.add_argument("--arm", default="always")

    p = sub.add_parser("compare", help="field-by-field agreement of two run folders' records, episode by episode")
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    p.add_argument("--arms", nargs="*", help="only these arms (default: every arm both folders hold)")

    p = sub.add_parser(
        "matched-random",
        help="the same-kind random control of a triggered arm at matched asks "
        "(prints the arm name; the FIPER controls of docs/results.md)",
    )
    p.add_argument("folder", type=Path, help="a run folder holding the arm's records")
    p.add_argument("arm")
    p.add_argument("--task", help="the task of the records (default: the only task the folder holds for the arm)")
    p.add_argument("--rows", type=int, default=8, help="env steps per replan (the policy's n_action_steps)")

    p = sub.add_parser("html", help="(re)write report.html of evaluation folders from what is on disk")
    p.add_argument("dirs", nargs="+", help="evaluation output folders (--out of eve-eval or eve-eval merge)")
    p.add_argument("--base-arm", default="base", help="the unsteered arm the others are paired with")
    p.add_argument("--page-size", type=int, default=25, help="episode-table rows per page")
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = _parser()
    a = ap.parse_args(argv)
    command = "eve-report " + " ".join(argv)
    if a.command == "headline":
        return headline.main(a.spec, a.results, a.docs, check=a.check, write=a.write)
    if a.command == "results-doc":
        return results_doc.main(a.results, check=a.check, write=a.write)
    if a.command == "tables":
        labels = tables.parse_labels(a.label)
        if a.kind == "shifts":
            print(tables.shift_table(a.folders, a.arms))
        elif a.kind == "grid":
            print(tables.grid_table(a.folders, a.arms))
        else:
            print(tables.arm_table(a.folders, a.arms, a.tasks, labels=labels))
        return 0
    if a.command == "frontier":
        frontier.write(
            a.folders,
            a.out,
            command=command,
            base=a.base,
            full=a.full,
            arms=a.arms,
            plots=not a.no_plots,
            labels=tables.parse_labels(a.label),
        )
        return 0
    if a.command == "diagnose-phases":
        return diagnose_phases.run(a.run, base=a.base, base_from=a.base_from, eps=a.eps, json_out=a.json)
    if a.command == "legibility-agreement":
        legibility_agreement.run(a.folders, command=command, out=a.out)
        return 0
    if a.command == "compare":
        print(compare_records.compare(a.a, a.b, a.arms))
        return 0
    if a.command == "pixel-compare":
        pixel_compare.compare(a.pixel_run, a.oracle_run, a.arm)
        return 0
    if a.command == "matched-random":
        return _matched_random(ap, a)
    # html
    if a.page_size < 1:
        ap.error(f"--page-size must be >= 1, got {a.page_size}")
    for d in a.dirs:
        if not has_records(d) and not Path(d, "manifest.json").is_file():
            ap.error(f"{d!r} is not an evaluation folder (no manifest.json or episodes.jsonl)")
    for d in a.dirs:
        print(f"report: {html_report.write_html_report(d, base_arm=a.base_arm, page_size=a.page_size).resolve()}")
    return 0


def _matched_random(ap: argparse.ArgumentParser, a: argparse.Namespace) -> int:
    records = RunDirectory(a.folder).read_records() if has_records(a.folder) else []
    tasks = sorted({r["task"] for r in records if r["arm"] == a.arm})
    if not tasks:
        ap.error(f"{a.folder}: no {a.arm!r} records")
    if a.task is None and len(tasks) > 1:
        ap.error(f"{a.folder} holds {a.arm!r} on {tasks}: name one with --task")
    try:
        name, _ = frontier.matched_random(records, a.task or tasks[0], a.arm, rows=a.rows)
    except ValueError as e:
        ap.error(str(e))
    if name not in ARMS:
        ap.error(f"the matched control {name!r} is not a preset arm (eve_gym.eval.presets)")
    print(name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
