"""Published numbers agree with the committed records they are generated from.

Chain: ``docs/results/<run>/episodes.jsonl.gz`` (one record per episode, gzip-compressed) -> ``summary.json``
(:func:`eve_gym.reporting.report.summarize`) -> the tables of README.md and docs/results.md
(``eve-report tables``, ``eve-report results-doc``); ``eve_gym/checkpoints/*/card.json`` -> the card's
README.md and the checkpoint table (``python -m eve_gym.policies.cards``). Each link is regenerated
here and compared with what is committed. Layout (column widths) is compared with runs of spaces
collapsed: a wider column is not a different number.
"""
from __future__ import annotations

import gzip
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from eve_gym.cli.report import main as report_main
from eve_gym.policies.cards import checkpoint_table
from eve_gym.policies.factory import CHECKPOINT_DIR, available_checkpoints
from eve_gym.reporting import results_doc
from eve_gym.reporting.headline import Records, load_spec, render_table
from eve_gym.reporting.report import summarize
from eve_gym.reporting.results_doc import table_command
from eve_gym.runs import RunDirectory, gzip_bytes, read_records, read_text
from eve_gym.stats import wilson_interval

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "docs" / "results"
RUNS = sorted({p.parent.name for p in [*RESULTS.glob("*/episodes.jsonl"), *RESULTS.glob("*/episodes.jsonl.gz")]})
README = (ROOT / "README.md").read_text(encoding="utf-8")
#: the README's results page (Table 1, the shift grid, the ablations, the checkpoint table)
FINDINGS = (ROOT / "docs" / "findings.md").read_text(encoding="utf-8")
CARDS = [n for n in available_checkpoints() if (CHECKPOINT_DIR / n / "card.json").is_file()]
RESULTS_MD = (ROOT / "docs" / "results.md").read_text(encoding="utf-8")


def _norm(text: str) -> str:
    return "\n".join(re.sub(r"[ \t]+", " ", line).strip() for line in text.strip().splitlines())


def _close(a, b) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        if a is None or b is None:  # strict JSON writes an undefined value (NaN) as null
            return (a is None or math.isnan(a)) and (b is None or math.isnan(b))
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12) or (math.isnan(a) and math.isnan(b))
    return a == b


def _diff(got: dict, want: dict, where: str) -> list[str]:
    out = []
    for key in want:
        if isinstance(want[key], dict) and isinstance(got.get(key), dict):
            out += _diff(got[key], want[key], f"{where}.{key}")
        elif not _close(got.get(key), want[key]):
            out.append(f"{where}.{key}: records give {got.get(key)!r}, summary.json has {want[key]!r}")
    return out


def test_published_runs_are_committed():
    assert len(RUNS) >= 7, RUNS  # steering x2, ablations, ceilings, shifts x3


def test_committed_records_are_compressed_reproducibly():
    """docs/results keeps its records as episodes.jsonl.gz (scripts/publish_run.sh): the tracked tree must fit a
    64 MiB device machine (docs/scaling.md); gzip header mtime 0 and no file name, so the same records give the
    same bytes; every line a whole record."""
    plain = sorted(str(p.relative_to(RESULTS)) for p in RESULTS.rglob("episodes.jsonl"))
    assert plain == [], f"publish these compressed (scripts/publish_run.sh): {plain}"
    files = sorted(RESULTS.rglob("episodes.jsonl.gz"))
    assert len(files) >= len(RUNS)
    for f in files:
        raw = f.read_bytes()
        assert raw[:3] == b"\x1f\x8b\x08" and raw[4:8] == b"\0\0\0\0" and not raw[3] & 0x08, f
        assert len(read_records(f)) == gzip.decompress(raw).count(b"\n"), f


@pytest.mark.parametrize("run", RUNS)
def test_published_summary_is_the_summary_of_its_records(run):
    """success (k, n, rate, Wilson), the paired statistics and the failure modes of every task and arm."""
    folder = RESULTS / run
    committed = json.loads((folder / "summary.json").read_text())
    fresh = summarize(RunDirectory(folder).read_records(), base_arm=committed.get("base_arm", "base"))
    assert set(fresh["per_task"]) == set(committed["per_task"])
    problems = []
    for task, arms in committed["per_task"].items():
        assert set(fresh["per_task"][task]) == set(arms), task
        for arm, row in arms.items():
            for part in ("success", "paired", "failure_modes"):
                want, got = row.get(part), fresh["per_task"][task][arm].get(part)
                if want is None or got is None:
                    if want != got:
                        problems.append(f"{task}/{arm}.{part}: records give {got!r}, summary.json {want!r}")
                    continue
                problems += _diff(got, want, f"{task}/{arm}.{part}")
    assert problems == []


def _readme_table_commands(text: str) -> list[tuple[list[str], str]]:
    """``(argv, the name of the generated table that follows)`` for every ``eve-report tables`` line in a bash
    block of ``text``."""
    out = []
    for m in re.finditer(r"```bash\n(.*?)```\n\n<!-- eve-report:([\w.-]+) -->", text, re.S):
        for line in m.group(1).splitlines():
            if line.startswith("eve-report tables"):
                out.append((line.split()[1:], m.group(2)))
    return out


def test_findings_table_commands_are_the_spec_and_print_its_tables(capsys):
    """The `eve-report tables` line above each table of docs/findings.md is the spec's, and prints (from
    summary.json) the table that eve-report headline generates from the records."""
    commands = _readme_table_commands(FINDINGS)
    assert len(commands) == 3  # Table 1, the shift x task grid, the ablations
    spec = load_spec(RESULTS / "tables.json")
    for argv, name in commands:
        assert " ".join(["eve-report", *argv]) == table_command(spec["tables"][name]), name
        assert report_main(argv) == 0
        printed = capsys.readouterr().out
        assert _norm(printed) == _norm(render_table(name, spec, Records(RESULTS))), " ".join(argv)


def test_checkpoint_table_in_findings_and_results_is_the_cards():
    table = _norm(checkpoint_table())
    assert table.count("\n") == 1 + len(CARDS) and len(CARDS) >= 5
    assert table in _norm(FINDINGS)
    assert table in _norm(RESULTS_MD)


def test_results_doc_is_regenerated_from_the_records(capsys):
    """`eve-report results-doc --check`: every table, run section and templated note from the records."""
    code = results_doc.main(RESULTS, check=True, doc=ROOT / "docs" / "results.md")
    assert code == 0, capsys.readouterr().out[:4000]


@pytest.mark.parametrize("name", CARDS)
def test_checkpoint_card_success_figures_agree(name):
    """card.json's k/n, rate and Wilson interval agree with each other and with the card's README.md."""
    folder = CHECKPOINT_DIR / name
    e = json.loads((folder / "card.json").read_text())["eval"]
    k, n = e["successes"], e["episodes"]
    assert e["success_rate"] == pytest.approx(k / n)
    lo, hi = wilson_interval(k, n)
    assert e["wilson95"] == pytest.approx([lo, hi], abs=1e-9)
    line = (f"- success: {k}/{n} = {k / n:.2f} (Wilson 95% [{lo:.2f}, {hi:.2f}]), seeds {e['seed']}.."
            f"{e['seed'] + n - 1}, horizon {e['max_episode_steps']} steps")
    assert line in (folder / "README.md").read_text().splitlines()


@pytest.mark.parametrize("env", ["PickCube-v1", "PushCube-v1"])
def test_camera_shift_leaves_the_state_policies_episodes_unchanged(env):
    """README: `cam0.05` moves only the verifiers' camera; the committed base episodes equal nominal,
    seed by seed (outcome, length, label): a check of seeded determinism across two tasks of one run."""
    recs = RunDirectory(RESULTS / f"shifts_{env}").read_records()

    def episodes(task):
        return {r["episode_id"]: (r["success_once"], r["length"], r["failure_label"]) for r in recs
                if r["task"] == task and r["arm"] == "base"}

    nominal, cam = episodes(env), episodes(f"{env}@cam0.05")
    assert len(nominal) >= 30 and cam == nominal


def _check_command_blocks(path: Path, scripts: str, at_least: int) -> None:
    """Each `eve-report <scripts> ...` line of ``path`` is followed by a block equal to what it prints."""
    text = path.read_text()
    blocks = re.findall(rf"`(eve-report (?:{scripts}) [^`]+)`\n\n```\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= at_least
    for command, block in blocks:
        proc = subprocess.run([sys.executable, "-m", "eve_gym.cli.report", *command.split()[1:]], cwd=ROOT,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert _norm(proc.stdout) == _norm(block), command


def test_phase_diagnosis_is_regenerated_by_its_commands():
    """docs/results/diagnosis/phases.md: each command's output block equals what it prints on the committed records."""
    _check_command_blocks(RESULTS / "diagnosis" / "phases.md", "diagnose-phases", 4)


def test_pixel_verifier_results_are_regenerated_by_their_commands():
    """docs/results/pixel/pixel.md: each command's output block equals what it prints on the committed records."""
    _check_command_blocks(RESULTS / "pixel" / "pixel.md", "pixel-compare", 2)


def test_legibility_agreement_is_regenerated_from_its_committed_calls():
    """docs/results/legibility_agreement: the table its command prints from calls.jsonl is the committed one."""
    folder = RESULTS / "legibility_agreement"
    text = (folder / "legibility_agreement.md").read_text()
    command = text.splitlines()[0].strip("`")
    assert command.startswith("eve-report legibility-agreement docs/results/legibility_agreement")
    proc = subprocess.run([sys.executable, "-m", "eve_gym.cli.report", "legibility-agreement", str(folder)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    body = lambda s: _norm("\n".join(s.splitlines()[1:]))  # noqa: E731 - the first line is the command itself
    assert body(proc.stdout) == body(text)


def test_results_doc_check_fails_when_a_record_changes_a_figure_of_its_prose(tmp_path, capsys):
    """The notes of sections.json and the pages results.md includes quote their figures through templates: one
    record changed in a copy of docs/results changes them, and `results-doc --check` fails with that diff."""
    folder, arm = "hold_PickCube-v1_qpos0.1", "always_pivot_hold"
    results = tmp_path / "results"
    results.mkdir()
    for entry in RESULTS.iterdir():
        if entry.name not in (folder, "header.md"):
            (results / entry.name).symlink_to(entry)
    shutil.copytree(RESULTS / folder, results / folder)
    # an included page goes through the same templates
    (results / "header.md").write_text((RESULTS / "header.md").read_text() + f"\n\n{{{{kn {folder} {arm}}}}} held.\n")
    gz = results / folder / "episodes.jsonl.gz"
    lines = read_text(gz).splitlines()
    for i, line in enumerate(lines):  # the first successful always_pivot_hold episode now fails
        rec = json.loads(line)
        if rec["arm"] == arm and rec["success_once"]:
            rec["success_once"] = rec["success_at_end"] = False
            lines[i] = json.dumps(rec)
            break
    gz.write_bytes(gzip_bytes(("\n".join(lines) + "\n").encode()))
    assert results_doc.main(results, check=True, doc=ROOT / "docs" / "results.md") == 1
    diff = capsys.readouterr().out
    assert "+82/100 held." in diff  # the included page
    assert "`always_pivot_hold` reaches +0.31 (82/100, p = " in diff  # the frontier's note
    assert "-Success gain against verifier calls" in diff and "+0.32 (83/100" in diff
