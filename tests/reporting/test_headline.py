"""eve-report headline: the published tables regenerate from the committed records, and the check fails when a
record, the aggregation rule or a table cell disagrees (each perturbed here on a copy)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from eve_gym.cli.report import main as report_main
from eve_gym.reporting import headline
from eve_gym.reporting.headline import NotRun, Records, SpecError, format_p, render_template
from eve_gym.runs import gzip_bytes, read_text

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"
SPEC = RESULTS / "tables.json"
DOCS = [ROOT / "README.md", ROOT / "docs" / "findings.md", ROOT / "docs" / "results.md"]
#: the run folder perturbed below and a README cell it fills ("Where steering pays", PickCube diffusion)
FOLDER, ARM, TASK = "hold_PickCube-v1_qpos0.1", "always_pivot_hold", "PickCube-v1@qpos0.1"


def _check(capsys, results=RESULTS, docs=DOCS, spec=SPEC) -> tuple[int, str]:
    code = headline.main(spec, results, docs, check=True)
    return code, capsys.readouterr().out


def _results_copy(tmp_path: Path, perturbed: str) -> Path:
    """docs/results as links to the committed folders, but ``perturbed``, copied (episodes.jsonl.gz, summary.json)."""
    out = tmp_path / "results"
    out.mkdir()
    for entry in RESULTS.iterdir():
        if entry.name != perturbed:
            (out / entry.name).symlink_to(entry)
    (out / perturbed).mkdir()
    for name in ("episodes.jsonl.gz", "summary.json"):
        shutil.copy(RESULTS / perturbed / name, out / perturbed / name)
    return out


def test_headline_tables_agree_with_the_committed_records(capsys):
    """Every table between markers in README.md and docs/results.md is what the records give today."""
    code, diff = _check(capsys)
    assert code == 0, diff[:4000]
    names = {n for doc in DOCS for n in headline.marker_names(doc.read_text())}
    assert {"where-steering-pays", "table1", "shift-grid", "frontier", "checkpoints"} <= names
    assert names == set(headline.load_spec(SPEC)["tables"]) | headline.prose_names(RESULTS)
    assert {"findings-hold", "findings-where-steering-pays"} <= headline.prose_names(RESULTS)


def test_check_fails_when_a_record_changes(capsys, tmp_path):
    results = _results_copy(tmp_path, FOLDER)
    gz = results / FOLDER / "episodes.jsonl.gz"
    lines = read_text(gz).splitlines()  # the committed records, compressed
    for i, line in enumerate(lines):  # the first successful always_pivot_hold episode now fails
        rec = json.loads(line)
        if rec["arm"] == ARM and rec["task"] == TASK and rec["success_once"]:
            rec["success_once"] = rec["success_at_end"] = False
            lines[i] = json.dumps(rec)
            break
    else:
        pytest.fail(f"no successful {ARM} episode in {FOLDER}")
    gz.write_bytes(gzip_bytes(("\n".join(lines) + "\n").encode()))
    code, diff = _check(capsys, results=results)
    assert code == 1
    assert "-| PickCube-v1@qpos0.1, diffusion | 51/100 |" in diff
    assert "| 82/100 (+0.31, p = " in diff  # 83/100 -> 82/100, from the perturbed record
    assert "+  | dear (a remote 8B VLM" in diff  # the README's which-arm table reads the same arm
    assert "gives 82/100 (+0.31, p = " in diff  # and findings.md's prose (docs/results/prose/findings-hold.md)


def test_check_fails_when_the_aggregation_rule_changes(capsys, monkeypatch):
    """A summary rule that drops each arm's last episode is not the one the tables were made with."""
    real = headline.summarize

    def drop_last(records, base_arm="base"):
        records = list(records)
        last = max(r["episode_id"] for r in records)
        return real([r for r in records if r["episode_id"] != last], base_arm=base_arm)

    monkeypatch.setattr(headline, "summarize", drop_last)
    code, diff = _check(capsys)
    assert code == 1 and "/99" in diff


def test_check_fails_when_a_table_cell_is_edited_and_write_mends_it(capsys, tmp_path):
    readme = tmp_path / "README.md"
    text = (ROOT / "README.md").read_text()
    cell = "| 83/100 (+0.32, p = 4.4e-7) |"
    assert text.count(cell) == 1
    readme.write_text(text.replace(cell, "| 84/100 (+0.33, p = 4.4e-7) |"))
    code, diff = _check(capsys, docs=[readme])
    assert code == 1 and "-| PickCube-v1@qpos0.1, diffusion" in diff and "84/100" in diff
    assert headline.main(SPEC, RESULTS, [readme], write=True) == 0
    assert readme.read_text() == text


def test_cli_check_exits_1_with_a_diff(capsys, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text((ROOT / "README.md").read_text().replace("| 93/100 |", "| 94/100 |", 1))
    args = ["headline", "--check", "--spec", str(SPEC), "--results", str(RESULTS), "--docs", str(readme)]
    assert report_main(args) == 1
    assert "+| PickCube-v1@qpos0.1, diffusion" in capsys.readouterr().out


def test_a_cell_whose_run_does_not_exist_prints_not_run(tmp_path):
    spec = {
        "tables": {
            "t": {
                "kind": "cells",
                "columns": ["row", "a", "b"],
                "rows": [
                    {
                        "row": "r",
                        "folder": FOLDER,
                        "cells": [
                            {"folder": "no_such_folder", "cell": "{{paired ensemble}}"},
                            {"cell": "{{paired no_such_arm}}", "else": "not run (held: {{kn always_pivot_hold}})"},
                        ],
                    }
                ],
            }
        }
    }
    table = headline.render_table("t", spec, Records(RESULTS))
    assert table.splitlines()[-1] == "| r | not run | not run (held: 83/100) |"


def test_templates_read_each_field_from_the_records():
    rec = Records(RESULTS)
    got = render_template(
        "{{kn always_pivot_hold}}; {{dp always_pivot_hold}}; {{rl always_pivot_hold}}; "
        "{{calls always_pivot_hold}}; {{against always_pivot_hold}}",
        rec,
        FOLDER,
    )
    assert got == "83/100; +0.32, p = 4.4e-7; 37/5; 6.5; 83/100 against 51/100"
    ceiling = "{{against simpler_variants_PutCubeOnPlatePixels-v1 ceiling PutCubeOnPlatePixels-v1@light0.5}}"
    assert render_template(ceiling, rec) == "11/20 against 7/20"
    with pytest.raises(NotRun):
        render_template("{{kn nothing_run_here}}", rec, FOLDER)
    with pytest.raises(SpecError, match="unknown field"):
        render_template("{{kdq always_pivot_hold}}", rec, FOLDER)
    with pytest.raises(SpecError, match="name the task"):
        render_template("{{kn simpler_variants_PutCubeOnPlatePixels-v1 ceiling}}", rec)


@pytest.mark.parametrize(
    ("p", "text"),
    [
        (1.0, "1.0"),
        (0.2999, "0.30"),
        (0.0224609375, "0.022"),
        (0.02, "0.020"),
        (0.0015, "0.0015"),
        (1.2e-4, "1.2e-4"),
        (7.8e-10, "7.8e-10"),
    ],
)
def test_format_p_prints_two_significant_figures(p, text):
    assert format_p(p) == text


def test_a_prose_figure_typed_over_is_caught_and_write_mends_it(capsys, tmp_path):
    """findings.md's prose blocks are rendered from docs/results/prose/*.md: a figure edited in the document (not in
    its source) fails the check, and --write puts the records' figure back."""
    findings = tmp_path / "findings.md"
    text = (ROOT / "docs" / "findings.md").read_text()
    typed = "`always_pivot_hold` gives 83/100 (+0.32"
    assert text.count(typed) == 1
    findings.write_text(text.replace(typed, "`always_pivot_hold` gives 84/100 (+0.32"))
    code, diff = _check(capsys, docs=[findings])
    assert code == 1 and "-  On PickCube-v1@qpos0.1 `always_pivot_hold` gives 84/100 (+0.32" in diff
    assert "+  On PickCube-v1@qpos0.1 `always_pivot_hold` gives 83/100 (+0.32" in diff
    assert headline.main(SPEC, RESULTS, [findings], write=True) == 0
    assert findings.read_text() == text


def test_a_prose_source_no_document_shows_fails_the_check(capsys, tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    for entry in RESULTS.iterdir():
        if entry.name != headline.PROSE:
            (results / entry.name).symlink_to(entry)
    shutil.copytree(RESULTS / headline.PROSE, results / headline.PROSE)
    (results / headline.PROSE / "findings-orphan.md").write_text("{{kn hold_PickCube-v1_qpos0.1 base}}\n")
    assert headline.main(SPEC, results, [], check=True) == 1  # no document: nothing rendered, every name missing
    err = capsys.readouterr().err
    assert err.startswith("eve-report headline: no document shows ")
    assert "findings-orphan" in err.strip().split(" shows ")[1].split(", ")
