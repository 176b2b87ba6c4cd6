"""eve_gym.reporting.diagnose_phases: rescued / lost by the phase where a steered episode left its base twin."""

from __future__ import annotations

from eve_gym.cli.report import main as report_main
from eve_gym.reporting import diagnose_phases
from eve_gym.runs import RunDirectory, make_record


def _load():
    return diagnose_phases


def _entry(replan, phase, z, pivot="red", primitive="up"):
    return {"replan": replan, "phase": phase, "choice": {"oracle-pivot": pivot, "oracle-primitive": primitive},
            "reference": z is not None, "z_nominal": z}


def _records():
    base = [make_record(arm="base", task="T", episode_id=i, seed=i, success_once=ok)
            for i, ok in enumerate([False, True, False, True, False])]
    logs = [
        [_entry(0, "pre-grasp", 0.0), _entry(1, "carry", 0.2)],        # 0: rescued, first change in carry
        [_entry(0, "pre-grasp", 0.3), _entry(1, "carry", 0.1)],        # 1: lost, changed in pre-grasp
        [_entry(0, "pre-grasp", None, pivot=None, primitive=None)],    # 2: failed, fallback only
        [_entry(0, "descend", 0.05, primitive=None)],                  # 3: kept
    ]
    steered = [make_record(arm="always", task="T", episode_id=i, seed=i, success_once=ok,
                           extra={"interventions": log})
               for i, (ok, log) in enumerate(zip([True, False, False, True], logs))]
    steered.append(make_record(arm="always", task="T", episode_id=4, seed=4, success_once=True))  # old record
    return base + steered


def test_outcomes_by_first_changing_phase_and_per_phase_counts():
    d = _load().diagnose(_records())[("T", "always")]
    assert d["episodes"] == 5 and d["no_log"] == 1
    assert dict(d["outcomes"]["carry"]) == {"rescued": 1}
    assert dict(d["outcomes"]["pre-grasp"]) == {"lost": 1}
    assert dict(d["outcomes"]["descend"]) == {"kept": 1}
    assert dict(d["outcomes"]["no change"]) == {"failed": 1}
    pre = d["phases"]["pre-grasp"]
    assert pre["interventions"] == 3 and pre["fallback"] == 1 and pre["changed"] == 1 and pre["with_z"] == 2
    assert pre["abstain:oracle-pivot"] == 1 and d["phases"]["descend"]["abstain:oracle-primitive"] == 1
    assert dict(d["ends"]["lost"]) == {"carry": 1} and dict(d["ends"]["failed"]) == {"pre-grasp": 1}


def test_cli_reads_a_run_folder(tmp_path, capsys):
    run = RunDirectory(tmp_path)
    run.write_manifest({"test": True})
    for r in _records():
        run.append(r)
    assert report_main(["diagnose-phases", str(tmp_path), "--json", str(tmp_path / "d.json")]) == 0
    text = capsys.readouterr().out
    assert "T | always vs base: 5 episodes, 1 without an intervention log" in text
    assert (tmp_path / "d.json").is_file()


def test_base_from_another_run(tmp_path, capsys):
    base_run, steered_run = RunDirectory(tmp_path / "b"), RunDirectory(tmp_path / "s")
    for run in (base_run, steered_run):
        run.write_manifest({"test": True})
    for r in _records():
        (base_run if r["arm"] == "base" else steered_run).append(r)
    assert report_main(["diagnose-phases", str(tmp_path / "s"), "--base-from", str(tmp_path / "b")]) == 0
    text = capsys.readouterr().out
    assert "5 episodes, 1 without an intervention log" in text and "without a base twin" not in text
