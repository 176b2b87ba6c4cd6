"""Issue 37's rule for the default arm (docs/results.md, "Choosing the default arm"), as pure functions.

The rule was written before its runs: each candidate arm's score is its smallest paired gain over the rows
(success(arm) - success(base) on the same seeds); the largest score wins; scores within ``tie`` of the best are a
tie, broken by fewer verifier calls per episode (mean over the rows), then in favour of the present default. A
policy family gets its own default only where its winner's score over the family's rows beats the overall winner's
score over the same rows by more than ``family_margin``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

__all__ = ["Cell", "RuleOutcome", "apply_rule", "family_defaults"]


@dataclass(frozen=True)
class Cell:
    """One arm on one row: its paired gain over the row's base arm and its verifier calls per episode."""

    gain: float
    calls: float


@dataclass(frozen=True)
class RuleOutcome:
    scores: dict[str, float]
    """arm -> smallest gain over the rows."""
    calls: dict[str, float]
    """arm -> mean verifier calls per episode over the rows."""
    tied: tuple[str, ...]
    """the arms within ``tie`` of the best score, in the order the tie-break ranks them."""
    choice: str


def apply_rule(
    cells: Mapping[str, Mapping[str, Cell]],
    candidates: Sequence[str],
    *,
    present: str,
    tie: float = 0.02,
    rows: Sequence[str] | None = None,
) -> RuleOutcome:
    """The rule over ``rows`` (all rows when None): ``cells[row][arm]``.

    Raises:
        ValueError: when a candidate has no cell on one of the rows (the rule decides nothing on part of the
            table: step 6), naming the missing cells.

    Example:
        >>> c = {"a": {"x": Cell(0.10, 12), "y": Cell(0.30, 6)}, "b": {"x": Cell(-0.19, 11), "y": Cell(0.14, 4)}}
        >>> apply_rule(c, ["x", "y"], present="x").choice
        'y'
        >>> apply_rule({"a": {"x": Cell(0.10, 12), "y": Cell(0.11, 6)}}, ["x", "y"], present="x").tied
        ('y', 'x')
    """
    rows = list(cells) if rows is None else list(rows)
    missing = [f"{arm} on {row}" for row in rows for arm in candidates if arm not in cells.get(row, {})]
    if missing:
        raise ValueError("the rule decides nothing on part of the table; missing: " + "; ".join(missing))
    if not rows:
        raise ValueError("no rows")
    scores = {a: min(cells[r][a].gain for r in rows) for a in candidates}
    calls = {a: sum(cells[r][a].calls for r in rows) / len(rows) for a in candidates}
    best = max(scores.values())
    # a tolerance of 1e-9 keeps "within 0.02" exact for k/100 differences
    tied = [a for a in candidates if scores[a] >= best - tie - 1e-9]
    tied.sort(key=lambda a: (calls[a], a != present))
    return RuleOutcome(scores=scores, calls=calls, tied=tuple(tied), choice=tied[0])


def family_defaults(
    cells: Mapping[str, Mapping[str, Cell]],
    families: Mapping[str, str],
    candidates: Sequence[str],
    *,
    present: str,
    tie: float = 0.02,
    family_margin: float = 0.05,
) -> tuple[RuleOutcome, dict[str, tuple[RuleOutcome, str]]]:
    """(the overall outcome, family -> (its outcome over its rows, the default it gets)).

    A family's default is its own winner only where that winner's score over the family's rows beats the overall
    winner's score over the same rows by more than ``family_margin``; else the overall choice.
    """
    overall = apply_rule(cells, candidates, present=present, tie=tie)
    out = {}
    for fam in dict.fromkeys(families.values()):
        rows = [r for r in cells if families[r] == fam]
        res = apply_rule(cells, candidates, present=present, tie=tie, rows=rows)
        own = res.scores[res.choice] > res.scores[overall.choice] + family_margin + 1e-9
        out[fam] = (res, res.choice if own else overall.choice)
    return overall, out


def _fmt(x: float) -> str:
    return f"{x:+.2f}"


def rule_table(spec: dict, lookup) -> str:
    """The Markdown of a ``{"kind": "default-rule"}`` table of ``docs/results/tables.json``.

    ``spec``: ``{"candidates": [ARM...], "present": ARM, "tie": 0.02, "family_margin": 0.05, "rows": [{"row":
    LABEL, "family": NAME, "folder": F, "task": T, "arms": {ARM: {"folder": F, "arm": RECORDED}}}]}`` (an arm
    without an entry is recorded under its own name in the row's folder). ``lookup(folder, arm, task)`` returns
    the arm's summary row (``paired``, ``cost``) or raises ``LookupError`` where it has not run.

    One line per row with each candidate's paired gain and calls per episode, then each candidate's score
    (smallest gain) and mean calls, and the rule's outcome overall and per family; while a cell is missing, the
    outcome says which (step 6: no decision on part of the table).
    """
    candidates, present = list(spec["candidates"]), spec["present"]
    tie, margin = float(spec.get("tie", 0.02)), float(spec.get("family_margin", 0.05))
    cells: dict[str, dict[str, Cell]] = {}
    families: dict[str, str] = {}
    lines = [
        "| row | family | " + " | ".join(f"`{a}`: gain, calls/ep" for a in candidates) + " |",
        "|" + "---|" * (2 + len(candidates)),
    ]
    for row in spec["rows"]:
        label, families[label] = row["row"], row["family"]
        cells[label], shown = {}, []
        for arm in candidates:
            where = row.get("arms", {}).get(arm, {})
            try:
                got = lookup(
                    where.get("folder", row["folder"]), where.get("arm", arm), where.get("task", row.get("task"))
                )
            except LookupError:
                shown.append("not run")
                continue
            p = got.get("paired")
            if not p:
                raise ValueError(f"default-rule row {label!r}: {arm} has no paired statistics")
            cells[label][arm] = Cell(gain=float(p["diff"]), calls=float(got["cost"]["verifier_calls"]))
            shown.append(f"{_fmt(cells[label][arm].gain)}, {cells[label][arm].calls:.1f}")
        lines.append(f"| {label} | {row['family']} | " + " | ".join(shown) + " |")
    lines.append("")
    try:
        overall, per_family = family_defaults(
            cells, families, candidates, present=present, tie=tie, family_margin=margin
        )
    except ValueError as e:
        lines.append(f"No decision (step 6): {e}; the default in code stays `{present}`.")
        return "\n".join(lines)
    lines.append(
        "Score (smallest gain over the rows) and mean calls per episode: "
        + "; ".join(f"`{a}` {_fmt(overall.scores[a])} at {overall.calls[a]:.1f}" for a in candidates)
        + "."
    )
    tied = (
        ""
        if len(overall.tied) < 2
        else f" (a tie within {tie:.2f} of {', '.join(f'`{a}`' for a in overall.tied)}, broken by fewer calls)"
    )
    lines.append(f"Outcome: `{overall.choice}`{tied}.")
    for fam, (res, default) in per_family.items():
        own = "its own default" if default != overall.choice else "the overall default"
        lines.append(
            f"- {fam}: winner `{res.choice}` ({_fmt(res.scores[res.choice])} over its rows; the overall "
            f"choice `{overall.choice}` scores {_fmt(res.scores[overall.choice])} there): {own}, `{default}`."
        )
    return "\n".join(lines)
