"""eve-report compare (eve_gym/reporting/compare_records.py): two run folders' records field by field."""

from __future__ import annotations

from eve_gym.cli.report import main as report_main
from eve_gym.reporting.compare_records import FIELDS, compare
from eve_gym.runs import RunDirectory, make_record


def _folder(path, lengths, successes):
    run = RunDirectory(path)
    run.write_manifest({"seeds": list(range(len(lengths)))})
    for i, (n, ok) in enumerate(zip(lengths, successes, strict=True)):
        for arm in ("base", "always"):
            run.append(make_record(arm=arm, task="T", episode_id=i, seed=i, length=n, success_once=ok))
    return path


def test_compare_counts_equal_fields_over_the_episodes_both_hold(tmp_path):
    a = _folder(tmp_path / "a", [10, 20, 30], [True, False, True])
    b = _folder(tmp_path / "b", [10, 21], [True, True])  # episode 2 only in a
    text = compare(a, b, ["base"])
    lines = text.splitlines()
    assert lines[0] == f"2 episodes in both (3 in {a}, 2 in {b})"
    assert "  length          equal in 1/2" in lines
    assert "  success_once    equal in 1/2" in lines
    assert lines[-1] == "  successes: 1 in a, 2 in b"
    assert len(lines) == 2 + len(FIELDS)
    assert compare(a, b).splitlines()[0] == f"4 episodes in both (6 in {a}, 4 in {b})"  # every arm


def test_eve_report_compare_prints_the_comparison(tmp_path, capsys):
    a = _folder(tmp_path / "a", [5], [True])
    b = _folder(tmp_path / "b", [5], [True])
    assert report_main(["compare", str(a), str(b), "--arms", "always"]) == 0
    assert capsys.readouterr().out.strip() == compare(a, b, ["always"])
