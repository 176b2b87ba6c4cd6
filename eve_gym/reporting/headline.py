"""The published headline tables, generated from the committed run records and held in the documents.

``docs/results/tables.json`` (the spec) says which run folder and arm fills which cell of each table; this module
summarizes each folder's records afresh (:func:`eve_gym.reporting.report.summarize`, the rule that
wrote its ``summary.json``) and renders the tables. A document carries a generated table between markers::

    <!-- eve-report:where-steering-pays -->
    | ... the table ... |
    <!-- /eve-report -->

A marker whose NAME is no table of the spec is a prose block: its body is ``docs/results/prose/NAME.md`` with
every template (below) replaced by its figure from the records, so that a sentence of findings.md or README.md
quotes its numbers from the records, not as a typed copy (edit the source, then ``--write``).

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
7/20``), ``calls`` (verifier calls per episode), ``interv`` (interventions per episode), ``diverged``
(diverged samples per episode), ``k``, ``n``, ``failed``, ``dk`` (paired difference in episodes, ``+3``),
``count`` (episodes of one failure label), ``gainshare`` and ``callshare`` (per cent of another arm's), and the
per-intervention figures of :mod:`eve_gym.reporting.figures`; options ``key=value`` after the words
(:func:`render_template`).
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
from eve_gym.policies.factory import CHECKPOINT_DIR
from eve_gym.reporting import default_rule, figures, frontier, tables
from eve_gym.reporting.report import summarize
from eve_gym.runs import RunDirectory, has_records

#: the committed run folders and the spec, relative to the repository root (where ``eve-report`` runs)
RESULTS = Path("docs") / "results"
SPEC = RESULTS / "tables.json"
#: the sources of the marked prose blocks (under RESULTS): ``prose/NAME.md`` fills ``<!-- eve-report:NAME -->``
PROSE = "prose"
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
    """Run folder -> the summary of its committed ``episodes.jsonl``, computed once per folder (and once per
    other pairing arm or seed range a template asks for)."""

    def __init__(self, results: Path = RESULTS):
        self.results = Path(results)

    def folder(self, name: str | Path) -> Path:
        return self.results / name

    @cache  # noqa: B019 - one Records per command; the folders are read once each
    def records(self, folder: Path) -> tuple[dict, ...]:
        return tuple(RunDirectory(folder).read_records())

    @cache  # noqa: B019
    def base_arm(self, folder: Path) -> str:
        committed = folder / "summary.json"
        return json.loads(committed.read_text()).get("base_arm", "base") if committed.is_file() else "base"

    @cache  # noqa: B019
    def summary(
        self, folder: Path, vs: str | None = None, seeds: str | None = None, episodes: str | None = None
    ) -> dict | None:
        """The summary of ``folder``'s records (those of ``seeds`` / ``episodes`` ranges only, when given), each
        arm paired with ``vs`` (default: the folder's base arm)."""
        if not has_records(folder):
            return None
        records = list(self.records(folder))
        if vs and ":" in vs:  # vs=FOLDER:ARM: that folder's arm joins these records as the pairing arm
            other, _, arm = vs.partition(":")
            if not has_records(self.folder(other)):
                raise NotRun(f"{other}: no run folder")
            records += [{**r, "arm": vs} for r in self.records(self.folder(other)) if r["arm"] == arm]
        if seeds or episodes:
            records = figures.select(records, seeds, episodes)
        return summarize(records, base_arm=vs or self.base_arm(folder))

    def for_tables(self, folder: Path) -> dict:
        got = self.summary(Path(folder))
        if got is None:
            raise SpecError(f"{folder}: no records (a table of eve_gym.reporting.tables names it)")
        return got

    def task_of(self, folder: str | Path, task: str | None) -> str:
        summary = self.summary(self.folder(folder))
        if summary is None:
            raise NotRun(f"{folder}: no run folder")
        per_task = summary["per_task"]
        if task is None:
            if len(per_task) != 1:
                raise SpecError(f"{folder} holds {len(per_task)} tasks ({', '.join(per_task)}): name the task")
            task = next(iter(per_task))
        return task

    def row(
        self,
        folder: str | Path,
        arm: str,
        task: str | None,
        vs: str | None = None,
        seeds: str | None = None,
        episodes: str | None = None,
    ) -> tuple[dict, str]:
        """(the summary row of ``arm`` on ``task`` in ``folder``, the task); :class:`NotRun` if there is none."""
        task = self.task_of(folder, task)
        summary = self.summary(self.folder(folder), vs, seeds, episodes)
        row = summary["per_task"].get(task, {}).get(arm)
        if not row or not row["success"]["n"]:
            raise NotRun(f"{folder}: no {arm!r} episodes on {task}" + (f" (seeds {seeds})" if seeds else ""))
        return row, task


def _paired(row: dict, what: str) -> dict:
    p = row.get("paired")
    if not p:
        raise SpecError(f"{what}: no paired statistics (is it the base arm, or does its folder lack one?)")
    return p


def _field(name: str, row: dict, what: str, options: dict | None = None, other: dict | None = None) -> str:
    options = options or {}
    s = row["success"]
    kn = f"{s['k']}/{s['n']}"
    if name == "kn":
        return kn
    if name == "k":
        return str(s["k"])
    if name == "n":
        return str(s["n"])
    if name == "failed":
        return str(s["n"] - s["k"])
    if name == "rate":
        return f"{s['rate']:.2f}"
    if name == "count":
        if "label" not in options:
            raise SpecError(f"{what}: count wants label=FAILURE_LABEL")
        return str(row["failure_modes"].get(options["label"], 0))
    if name in ("calls", "interv", "diverged"):
        value = row["cost"][{"calls": "verifier_calls", "interv": "interventions"}.get(name, name)]
        return f"{value:.{int(options.get('digits', 1))}f}"
    p = _paired(row, what)
    if name in ("gainshare", "callshare"):
        if other is None:
            raise SpecError(f"{what}: {name} wants of=ARM (the arm it is a share of)")
        if name == "callshare":
            return f"{100 * row['cost']['verifier_calls'] / other['cost']['verifier_calls']:.0f}"
        return f"{100 * p['diff'] / _paired(other, what)['diff']:.0f}"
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
        "dk": f"{p['rescued'] - p['lost']:+d}",
        "rescued": str(p["rescued"]),
        "lost": str(p["lost"]),
        "pairs": str(p["n_pairs"]),
        "base_kn": base_kn,
        "against": f"{kn} against {base_kn}",
    }
    if name not in fields:
        raise SpecError(f"{what}: unknown field {name!r}")
    return fields[name]


def card_kn(name: str) -> str:
    """``k/n`` of a shipped checkpoint's card (its held-out evaluation, ``python -m eve_gym.policies.cards``)."""
    path = CHECKPOINT_DIR / name / "card.json"
    if not path.is_file():
        raise SpecError(f"no card {path}")
    e = json.loads(path.read_text())["eval"]
    return f"{e['successes']}/{e['episodes']}"


def json_value(results: Path, file: str, keys: str, digits: str | None = None) -> str:
    """One value of a committed JSON file (``file`` under ``results``, else relative to the working directory, the
    repository root where ``eve-report`` runs), ``keys`` its path (``held_out/PickCube-v1@qpos0.2/auroc``)."""
    path = Path(results) / file
    if not path.is_file():
        path = Path(file)
    try:
        value = json.loads(path.read_text())
        for key in keys.split("/"):
            value = value[int(key)] if isinstance(value, list) else value[key]
    except (OSError, json.JSONDecodeError, KeyError, IndexError, ValueError) as e:
        raise SpecError(f"{file}: no value at {keys!r} ({type(e).__name__}: {e})") from e
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value)
    return f"{value:.{int(digits)}f}" if digits is not None else str(value)


#: the options a template may carry after its words (``key=value``)
OPTIONS = {"vs", "seeds", "episodes", "label", "of", "digits", "phase", "outcome", "verifier", "choice", "rows"}


def render_template(text: str, records: Records, folder: str | None = None, task: str | None = None) -> str:
    """``text`` with each ``{{ FIELD [FOLDER] ARM [TASK] [KEY=VALUE ...] }}`` replaced by its figure from the
    records; raises :class:`NotRun` when one names a run that does not exist.

    ``{{ card CHECKPOINT }}``: k/n of a shipped checkpoint's card; ``{{ json FILE KEY/PATH }}``: a value of a
    committed JSON file (:func:`json_value`). Options: ``vs=ARM2`` pairs the arm with ``ARM2``
    instead of the folder's base arm (``vs=FOLDER:ARM2``: that folder's arm, by episode id); ``seeds=A-B`` /
    ``episodes=A-B`` read only those episodes; ``of=ARM2`` (or ``of=FOLDER:ARM2``) names the arm a ``gainshare``
    (paired gain as a percentage of ARM2's) or ``callshare`` (verifier calls as a percentage of ARM2's) is taken of;
    ``label=L`` the failure label ``count`` counts; ``digits=N`` the decimals of ``calls``, ``interv`` and ``z``;
    ``phase``, ``outcome``, ``verifier``, ``choice``: the per-intervention figures of
    :mod:`eve_gym.reporting.figures` (``ends``, ``first``, ``z``, ``abstain``, ``answers``)."""

    def one(m: re.Match) -> str:
        words, options = [], {}
        for w in m.group(1).split():
            key, eq, value = w.partition("=")
            if not eq:
                words.append(w)
            elif key in OPTIONS:
                options[key] = value
            else:
                known = ", ".join(sorted(OPTIONS))
                raise SpecError(f"template {m.group(0)!r}: unknown option {key!r} (known: {known})")
        if len(words) == 2:
            (name, arm), where, on = words, folder, task
        elif len(words) == 3:
            name, where, arm = words
            on = task if where == folder else None
        elif len(words) == 4:
            name, where, arm, on = words
        else:
            raise SpecError(f"template {m.group(0)!r}: want {{{{ FIELD [FOLDER] ARM [TASK] [KEY=VALUE ...] }}}}")
        if name == "card":  # {{ card CHECKPOINT }}: the shipped checkpoint's card, k/n (eve_gym/checkpoints)
            return card_kn(arm)
        if name == "json":  # {{ json FILE KEY/PATH }}: one value of a committed JSON (a calibration, a benchmark)
            if len(words) != 3:
                raise SpecError(f"template {m.group(0)!r}: want {{{{ json FILE KEY/PATH [digits=N] }}}}")
            return json_value(records.results, words[1], words[2], options.get("digits"))
        if where is None:
            raise SpecError(f"template {m.group(0)!r} names no folder and has none around it")
        vs, seeds, episodes = options.get("vs"), options.get("seeds"), options.get("episodes")
        row, on = records.row(where, arm, on, vs, seeds, episodes)
        what = f"{where} {on} {arm}" + "".join(f" {k}={v}" for k, v in options.items())
        if name in figures.FIELDS:
            recs = list(records.records(records.folder(where)))
            if seeds or episodes:
                recs = figures.select(recs, seeds, episodes)
            try:
                return figures.figure(name, recs, on, arm, options, vs or records.base_arm(records.folder(where)))
            except figures.FigureError as e:
                raise SpecError(f"template {m.group(0)!r}: {e}") from e
        other = None
        if "of" in options:  # of=ARM2 (same folder and task) or of=FOLDER:ARM2 (that folder's only task)
            of_folder, _, of_arm = options["of"].rpartition(":")
            other = records.row(of_folder or where, of_arm, None if of_folder else on, vs, seeds, episodes)[0]
        return _field(name, row, what, options, other)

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


def prose_path(name: str, results: Path = RESULTS) -> Path:
    """The source of a marked prose block ``name``: ``docs/results/prose/NAME.md``."""
    return Path(results) / PROSE / f"{name}.md"


def prose_names(results: Path = RESULTS) -> set[str]:
    return {p.stem for p in (Path(results) / PROSE).glob("*.md")}


def render_block(name: str, spec: dict, records: Records) -> str:
    """The body of the marker pair ``name``: the spec's table of that name, else the prose block
    ``docs/results/prose/NAME.md`` with its ``{{ ... }}`` figures read from the records (:func:`render_template`)."""
    if name in spec["tables"]:
        return render_table(name, spec, records)
    source = prose_path(name, records.results)
    if source.is_file():
        return render_template(source.read_text(encoding="utf-8").rstrip("\n"), records)
    raise SpecError(f"marker {name!r}: no table of that name in the spec and no {source}")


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
                rendered[name] = render_block(name, spec, records)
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
        shown = {n for doc in docs for n in marker_names(Path(doc).read_text())}
        missing = (set(spec["tables"]) | prose_names(results)) - shown
        if missing:
            print(f"eve-report headline: no document shows {', '.join(sorted(missing))}", file=sys.stderr)
            return 1
    return 1 if bad else 0
