"""The published headline tables, generated from the committed run records and held in the documents.

``docs/results/tables.json`` (the spec) says which run folder and arm fills which cell of each table; this module
summarizes each folder's records afresh (:func:`eve_gym.reporting.report.summarize`, the rule that
wrote its ``summary.json``) and renders the tables. A document carries a generated table between markers::

    <!-- eve-report:where-steering-pays -->
    | ... the table ... |
    <!-- /eve-report -->

``eve-report headline --write`` rewrites the text between each pair of markers; ``--check`` exits 1 with a
unified diff where a document disagrees with the records (tests/reporting/test_headline.py runs it).

Spec (JSON): ``{"tables": {NAME: TABLE}}``, a TABLE one of

* ``{"kind": "cells", "columns": [...], "rows": [{"row": LABEL, "folder": F, "task": T, "cells": [CELL...]}]}``:
  a CELL is a template string (below) or ``{"cell": TEMPLATE, "folder": F, "task": T, "else": TEMPLATE}``; a cell
  whose run (folder, task or arm) does not exist prints its ``else`` or ``not run``. Adding a run is naming its
  folder in the cell.
* ``{"kind": "arms" | "grid" | "shifts", "folders": [...], "arms": [...], "labels": {...}}``: the tables of
  :mod:`eve_gym.reporting.tables` (``eve-report tables KIND ...``).
* ``{"kind": "frontier", "folders": [...], "arms": [...], "labels": {FOLDER: {RECORDED: SHOWN}}, "command": ...}``:
  :func:`eve_gym.reporting.frontier.markdown` (``eve-report frontier``).
* ``{"kind": "checkpoints"}``: :func:`eve_gym.policies.cards.checkpoint_table` (from the cards).
* ``{"kind": "default-rule", "candidates": [...], "present": ARM, "rows": [...]}``: issue 37's rule for the
  default arm applied to the rows (:func:`eve_gym.reporting.default_rule.rule_table`).

Templates: ``{{ FIELD [FOLDER] ARM [TASK] }}`` reads one figure of one (task, arm) of a run folder (FOLDER is a
name under docs/results; without it, the row's or the section's folder; without TASK, the folder's only task).
FIELDs: ``kn`` (``51/100``), ``rate`` (``0.51``), ``diff`` (paired difference to the base arm, ``+0.37``), ``p``
(its exact McNemar p, :func:`format_p`), ``dp`` (``+0.37, p = 7.8e-10``), ``paired`` (``88/100 (+0.37, p =
7.8e-10)``), ``kdp`` (``88/100, +0.37, p = 7.8e-10``), ``rl`` (rescued/lost, ``39/2``), ``rescued``, ``lost``,
``pairs``, ``base_kn`` (the base arm's k/n on the arm's own paired episodes), ``against`` (``11/20 against
7/20``), ``calls`` (verifier calls per episode), ``interv`` (interventions per episode).
"""

from __future__ import annotations

import difflib
import json
import math
import re
import sys
from collections.abc import Callable, Iterable
from functools import cache
from pathlib import Path

from eve_gym.policies.cards import checkpoint_table
from eve_gym.reporting import default_rule, frontier, tables
from eve_gym.reporting.report import summarize
from eve_gym.runs import RunDirectory, has_records

#: the committed run folders and the spec, relative to the repository root (where ``eve-report`` runs)
RESULTS = Path("docs") / "results"
SPEC = RESULTS / "tables.json"
#: the documents whose markers ``eve-report headline`` fills
DOCUMENTS = (Path("README.md"), Path("docs") / "findings.md", Path("docs") / "results.md")
NOT_RUN = "not run"
MARKER = re.compile(r"^([ \t]*)<!-- eve-report:([\w.-]+) -->\n(.*?)^[ \t]*<!-- /eve-report -->$", re.S | re.M)
PLACEHOLDER = re.compile(r"\{\{\s*(.*?)\s*\}\}")


class NotRun(LookupError):
    """A template names a run (folder, task or arm) that the committed records do not hold."""


class SpecError(ValueError):
    """The spec or a template is malformed: a one-line message, raised before anything is written."""


def format_p(p: float) -> str:
    """An exact McNemar p to two significant figures, as the tables print it: ``1.0``, ``0.30``, ``0.0015``,
    ``1.2e-4`` (below 0.001, the exponent without padding)."""
    if p >= 1e-3:
        decimals = max(1, 1 - math.floor(math.log10(p)))
        return f"{p:.{decimals}f}"
    mantissa, exponent = f"{p:.1e}".split("e")
    return f"{mantissa}e{int(exponent)}"


class Records:
    """Run folder -> the summary of its committed ``episodes.jsonl``, computed once per folder."""

    def __init__(self, results: Path = RESULTS):
        self.results = Path(results)

    def folder(self, name: str | Path) -> Path:
        return self.results / name

    @cache  # noqa: B019 - one Records per command; the folders are read once each
    def summary(self, folder: Path) -> dict | None:
        if not has_records(folder):
            return None
        committed = folder / "summary.json"
        base_arm = json.loads(committed.read_text()).get("base_arm", "base") if committed.is_file() else "base"
        return summarize(RunDirectory(folder).read_records(), base_arm=base_arm)

    def for_tables(self, folder: Path) -> dict:
        got = self.summary(Path(folder))
        if got is None:
            raise SpecError(f"{folder}: no records (a table of eve_gym.reporting.tables names it)")
        return got

    def row(self, folder: str | Path, arm: str, task: str | None) -> tuple[dict, str]:
        """(the summary row of ``arm`` on ``task`` in ``folder``, the task); :class:`NotRun` if there is none."""
        summary = self.summary(self.folder(folder))
        if summary is None:
            raise NotRun(f"{folder}: no run folder")
        per_task = summary["per_task"]
        if task is None:
            if len(per_task) != 1:
                raise SpecError(f"{folder} holds {len(per_task)} tasks ({', '.join(per_task)}): name the task")
            task = next(iter(per_task))
        row = per_task.get(task, {}).get(arm)
        if not row or not row["success"]["n"]:
            raise NotRun(f"{folder}: no {arm!r} episodes on {task}")
        return row, task


def _paired(row: dict, what: str) -> dict:
    p = row.get("paired")
    if not p:
        raise SpecError(f"{what}: no paired statistics (is it the base arm, or does its folder lack one?)")
    return p


def _field(name: str, row: dict, what: str) -> str:
    s = row["success"]
    kn = f"{s['k']}/{s['n']}"
    if name == "kn":
        return kn
    if name == "rate":
        return f"{s['rate']:.2f}"
    if name == "calls":
        return f"{row['cost']['verifier_calls']:.1f}"
    if name == "interv":
        return f"{row['cost']['interventions']:.1f}"
    p = _paired(row, what)
    dp = f"{p['diff']:+.2f}, p = {format_p(p['p_value'])}"
    if p["n_pairs"] != s["n"]:
        raise SpecError(f"{what}: {s['n']} episodes but {p['n_pairs']} pairs (name a folder where they agree)")
    base_kn = f"{s['k'] - p['rescued'] + p['lost']}/{p['n_pairs']}"
    fields = {
        "diff": f"{p['diff']:+.2f}",
        "p": format_p(p["p_value"]),
        "dp": dp,
        "paired": f"{kn} ({dp})",
        "kdp": f"{kn}, {dp}",
        "rl": f"{p['rescued']}/{p['lost']}",
        "rescued": str(p["rescued"]),
        "lost": str(p["lost"]),
        "pairs": str(p["n_pairs"]),
        "base_kn": base_kn,
        "against": f"{kn} against {base_kn}",
    }
    if name not in fields:
        raise SpecError(f"{what}: unknown field {name!r}")
    return fields[name]


def render_template(text: str, records: Records, folder: str | None = None, task: str | None = None) -> str:
    """``text`` with each ``{{ FIELD [FOLDER] ARM [TASK] }}`` replaced by its figure from the records; raises
    :class:`NotRun` when one names a run that does not exist."""

    def one(m: re.Match) -> str:
        words = m.group(1).split()
        if len(words) == 2:
            (name, arm), where, on = words, folder, task
        elif len(words) == 3:
            name, where, arm = words
            on = task if where == folder else None
        elif len(words) == 4:
            name, where, arm, on = words
        else:
            raise SpecError(f"template {m.group(0)!r}: want {{{{ FIELD [FOLDER] ARM [TASK] }}}}")
        if where is None:
            raise SpecError(f"template {m.group(0)!r} names no folder and has none around it")
        row, on = records.row(where, arm, on)
        return _field(name, row, f"{where} {on} {arm}")

    return PLACEHOLDER.sub(one, text)


def _cell(cell: str | dict, records: Records, folder: str | None, task: str | None) -> str:
    if isinstance(cell, str):
        cell = {"cell": cell}
    folder, task = cell.get("folder", folder), cell.get("task", task)
    try:
        return render_template(cell["cell"], records, folder, task)
    except NotRun:
        return render_template(cell["else"], records, folder, task) if "else" in cell else NOT_RUN


def cells_table(spec: dict, records: Records) -> str:
    cols = spec["columns"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for row in spec["rows"]:
        if len(row["cells"]) != len(cols) - 1:
            raise SpecError(f"row {row['row']!r}: {len(row['cells'])} cells for {len(cols) - 1} columns")
        cells = [_cell(c, records, row.get("folder"), row.get("task")) for c in row["cells"]]
        lines.append("| " + " | ".join([row["row"], *cells]) + " |")
    return "\n".join(lines)


def render_table(name: str, spec: dict, records: Records) -> str:
    """The Markdown of the spec's table ``name``."""
    t = spec["tables"].get(name)
    if t is None:
        raise SpecError(f"no table {name!r} in the spec (it has {', '.join(spec['tables'])})")
    kind = t.get("kind")
    folders = [records.folder(f) for f in t.get("folders", [])]
    if kind == "cells":
        return cells_table(t, records)
    if kind == "arms":
        labels = t.get("labels") or {}
        return tables.arm_table(
            folders, t["arms"], t.get("tasks"), labels={"": labels} if labels else None, summaries=records.for_tables
        )
    if kind == "grid":
        return tables.grid_table(folders, t["arms"], summaries=records.for_tables)
    if kind == "shifts":
        return tables.shift_table(folders, t["arms"], summaries=records.for_tables)
    if kind == "frontier":
        table = frontier.compute(folders, arms=t.get("arms"), labels=t.get("labels"))
        return frontier.markdown(table, t["command"]).rstrip()
    if kind == "checkpoints":
        return checkpoint_table()
    if kind == "default-rule":
        try:
            return default_rule.rule_table(t, lambda folder, arm, task: records.row(folder, arm, task)[0])
        except (KeyError, ValueError) as e:
            raise SpecError(f"table {name!r}: {e}") from e
    raise SpecError(f"table {name!r}: unknown kind {kind!r}")


def load_spec(path: Path = SPEC) -> dict:
    try:
        spec = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SpecError(f"{path}: {e}") from e
    if not isinstance(spec.get("tables"), dict):
        raise SpecError(f'{path}: want {{"tables": {{NAME: TABLE}}}}')
    return spec


def block(name: str, body: str, indent: str = "") -> str:
    """A generated table between its markers (``indent`` before every line: a table inside a list item)."""
    lines = [f"<!-- eve-report:{name} -->", *body.splitlines(), "<!-- /eve-report -->"]
    return "\n".join(indent + line if line else line for line in lines)


def fill(text: str, render: Callable[[str], str]) -> str:
    """``text`` with the body of every marker pair replaced by ``render(name)``."""
    return MARKER.sub(lambda m: block(m.group(2), render(m.group(2)), m.group(1)), text)


def marker_names(text: str) -> list[str]:
    return [m.group(2) for m in MARKER.finditer(text)]


def main(
    spec_path: Path = SPEC,
    results: Path = RESULTS,
    docs: Iterable[Path] = DOCUMENTS,
    *,
    check: bool = False,
    write: bool = False,
) -> int:
    """``eve-report headline``: prints every table (no flag), rewrites the documents' marked tables (``write``),
    or exits 1 with a diff where a document disagrees (``check``)."""
    try:
        spec = load_spec(spec_path)
        records = Records(results)
        rendered: dict[str, str] = {}

        def render(name: str) -> str:
            if name not in rendered:
                rendered[name] = render_table(name, spec, records)
            return rendered[name]

        if not (check or write):
            for name in spec["tables"]:
                print(block(name, render(name)) + "\n")
            return 0
        bad = 0
        for doc in docs:
            text = Path(doc).read_text(encoding="utf-8")
            new = fill(text, render)
            if new == text:
                continue
            if write:
                Path(doc).write_text(new, encoding="utf-8")
                print(f"eve-report headline: rewrote {doc}", file=sys.stderr)
            else:
                bad += 1
                sys.stdout.writelines(
                    difflib.unified_diff(
                        text.splitlines(True), new.splitlines(True), f"{doc} (committed)", f"{doc} (from the records)"
                    )
                )
    except SpecError as e:
        print(f"eve-report headline: error: {e}", file=sys.stderr)
        return 2
    if check:
        missing = set(spec["tables"]) - {n for doc in docs for n in marker_names(Path(doc).read_text())}
        if missing:
            print(f"eve-report headline: no document shows {', '.join(sorted(missing))}", file=sys.stderr)
            return 1
    return 1 if bad else 0
