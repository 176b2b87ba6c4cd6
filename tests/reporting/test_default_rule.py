"""Issue 37's rule for the default arm (docs/results.md "Choosing the default arm"), pinned on small tables."""

from __future__ import annotations

import pytest

from eve_gym.reporting.default_rule import Cell, apply_rule, family_defaults, rule_table


def _cells(**rows):
    return {r: {a: Cell(*v) for a, v in arms.items()} for r, arms in rows.items()}


def test_the_largest_smallest_gain_wins():
    cells = _cells(r1={"x": (0.30, 12), "y": (0.10, 6)}, r2={"x": (-0.19, 11), "y": (0.02, 4)})
    out = apply_rule(cells, ["x", "y"], present="x")
    assert out.scores == pytest.approx({"x": -0.19, "y": 0.02})
    assert out.calls == pytest.approx({"x": 11.5, "y": 5.0})
    assert out.choice == "y" and out.tied == ("y",)


def test_scores_within_two_episodes_are_a_tie_broken_by_fewer_calls_then_the_present_default():
    # x scores 0.10, y 0.08: a tie (0.02 is two episodes in 100), y asks less
    cells = _cells(r1={"x": (0.10, 12), "y": (0.08, 6)})
    assert apply_rule(cells, ["x", "y"], present="x").choice == "y"
    # 0.03 apart: no tie, the higher score wins whatever it costs
    cells = _cells(r1={"x": (0.11, 12), "y": (0.08, 6)})
    assert apply_rule(cells, ["x", "y"], present="x").choice == "x"
    # equal scores and calls: the present default stays
    cells = _cells(r1={"x": (0.10, 6), "y": (0.10, 6)})
    assert apply_rule(cells, ["x", "y"], present="y").choice == "y"
    assert apply_rule(cells, ["x", "y"], present="x").choice == "x"


def test_no_decision_on_part_of_the_table():
    cells = _cells(r1={"x": (0.10, 12), "y": (0.08, 6)}, r2={"x": (0.2, 10)})
    with pytest.raises(ValueError, match="y on r2"):
        apply_rule(cells, ["x", "y"], present="x")


def test_a_family_gets_its_own_default_only_by_more_than_the_margin():
    cells = _cells(
        a1={"x": (0.30, 12), "y": (0.20, 6)},
        a2={"x": (0.25, 12), "y": (0.15, 6)},
        p1={"x": (-0.20, 11), "y": (0.10, 4)},
        f1={"x": (0.00, 10), "y": (0.04, 5)},
    )
    families = {"a1": "state", "a2": "state", "p1": "pixel", "f1": "fetch"}
    overall, fams = family_defaults(cells, families, ["x", "y"], present="x")
    assert overall.choice == "y"  # y's worst row +0.04 beats x's -0.20
    # state: x scores 0.25 against y's 0.15 there: by 0.10 > 0.05, so x is the state family's own default
    assert fams["state"][0].choice == "x" and fams["state"][1] == "x"
    # fetch: y wins there too; pixel: y
    assert fams["fetch"][1] == "y" and fams["pixel"][1] == "y"
    # a margin of 0.10 or more keeps the overall default for the state family
    _, fams = family_defaults(cells, families, ["x", "y"], present="x", family_margin=0.10)
    assert fams["state"][1] == "y"


def test_the_rendered_table_reads_the_records_through_lookup_and_says_what_is_missing():
    rows = {("F1", "x"): (0.30, 12.0), ("F1", "y"): (0.20, 6.0), ("F2", "x"): (-0.10, 11.0)}

    def lookup(folder, arm, task):
        if (folder, arm) not in rows:
            raise LookupError(arm)
        gain, calls = rows[(folder, arm)]
        return {"paired": {"diff": gain}, "cost": {"verifier_calls": calls}}

    spec = {
        "candidates": ["x", "y"],
        "present": "x",
        "rows": [{"row": "A", "family": "s", "folder": "F1"}, {"row": "B", "family": "p", "folder": "F2"}],
    }
    text = rule_table(spec, lookup)
    assert "| A | s | +0.30, 12.0 | +0.20, 6.0 |" in text and "| B | p | -0.10, 11.0 | not run |" in text
    assert "No decision (step 6)" in text and "y on B" in text and "stays `x`" in text
    rows[("F2", "y")] = (0.05, 5.0)
    text = rule_table(spec, lookup)
    assert "Outcome: `y`." in text and "`x` -0.10 at 11.5; `y` +0.05 at 5.5" in text
    # an arm recorded under another name, in another folder
    spec["rows"][0]["arms"] = {"x": {"folder": "F2", "arm": "y"}}
    assert "| A | s | +0.05, 5.0 |" in rule_table(spec, lookup)
