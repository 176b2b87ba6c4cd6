"""eve_gym.reporting.frontier: the success-vs-calls frontier, its matched random control and the issue-13 goal."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from eve_gym.reporting import frontier as frontier_module
from eve_gym.reporting.tables import parse_labels
from eve_gym.runs import _dumps, make_record

TASK = "PickCube-v1@qpos0.1"


@pytest.fixture(scope="module")
def frontier():
    return frontier_module


def write_run(folder: Path, arms: dict[str, tuple[int, float]], n: int = 40, errors: dict | None = None) -> Path:
    """Arm -> (episodes 0..k-1 succeed, verifier calls per episode), as eve-eval's episodes.jsonl."""
    folder.mkdir(parents=True)
    lines = []
    for arm, (k, calls) in arms.items():
        for i in range(n):
            err = "RuntimeError: boom" if (errors or {}).get(arm) == i else None
            lines.append(_dumps(make_record(arm=arm, task=TASK, episode_id=i, seed=1000 + i, success_once=i < k,
                                            verifier_calls=int(calls), triggers=int(calls) // 2, error=err)))
    (folder / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    return folder


def test_frontier_pairs_arms_and_picks_the_matched_random_control(frontier, tmp_path):
    run = write_run(tmp_path / "run", {"base": (10, 0), "always": (30, 20), "good": (28, 6),
                                       "random0.35": (12, 7), "random0.65": (20, 13), "late": (14, 12)},
                    errors={"good": 39})
    table = frontier.write([run], tmp_path / "out", command=f"eve-report frontier {run} --out {tmp_path / 'out'}")
    rows = {r["arm"]: r for r in table[TASK]}
    good = rows["good"]
    assert (good["k"], good["n"]) == (28, 39)  # the crashed episode is left out
    assert good["matched_random"] == "random0.35" and rows["late"]["matched_random"] == "random0.65"
    assert good["vs_base"]["diff"] == pytest.approx(18 / 39) and good["vs_base"]["rescued"] == 18
    assert good["vs_random"]["rescued"] == 16 and good["vs_random"]["lost"] == 0
    assert good["vs_random"]["p_value"] < 1e-4
    assert good["call_share"] == pytest.approx(6 / 20) and good["gain_share"] == pytest.approx((18 / 39) / 0.5)
    assert good["goal"] and not rows["late"]["goal"] and not rows["always"]["goal"]
    assert rows["random0.35"]["matched_random"] is None and rows["base"]["vs_base"] is None
    assert [r["arm"] for r in table[TASK]][0] == "base"
    md = (tmp_path / "out" / "frontier.md").read_text()
    assert "| `good` | 28/39 | +0.46 |" in md and "random0.35" in md
    saved = json.loads((tmp_path / "out" / "frontier.json").read_text())
    assert saved["tasks"][TASK][0]["arm"] == "base"
    assert (tmp_path / "out" / "frontier.png").stat().st_size > 10_000
    assert "random0.65" in (tmp_path / "out" / "frontier.html").read_text()


def test_frontier_first_folder_wins_and_needs_a_base_arm(frontier, tmp_path):
    a = write_run(tmp_path / "a", {"base": (10, 0), "always": (30, 20)})
    b = write_run(tmp_path / "b", {"base": (40, 0), "random0.5": (20, 10)})
    table = frontier.frontier(frontier.load([a, b]))
    rows = {r["arm"]: r for r in table[TASK]}
    assert rows["base"]["k"] == 10 and rows["random0.5"]["vs_base"]["diff"] == pytest.approx(0.25)
    c = write_run(tmp_path / "c", {"always": (30, 20)})
    with pytest.raises(SystemExit, match="no 'base' arm"):
        frontier.frontier(frontier.load([c]))


def test_frontier_pairs_an_arm_with_the_random_arm_of_its_own_kind(frontier, tmp_path):
    # always_pivot_hold's calls are nearest random0.2 (the ensemble), but its same-kind control is the random
    # arm with the same verifiers and hold: random0.5_pivot_hold
    run = write_run(tmp_path / "run", {"base": (10, 0), "always": (30, 20), "always_pivot_hold": (29, 6),
                                       "random0.2": (14, 6), "random0.5_pivot_hold": (25, 8)})
    rows = {r["arm"]: r for r in frontier.frontier(frontier.load([run]))[TASK]}
    held = rows["always_pivot_hold"]
    assert held["family"] == "reference hold" and held["matched_random"] == "random0.2"
    assert held["kind_random"] == "random0.5_pivot_hold" and held["vs_kind_random"]["rescued"] == 4
    assert rows["always"]["kind_random"] == "random0.2"  # the ensemble arms are paired with the ensemble random arm
    assert frontier.kind("random0.5_pivot_hold") == "_pivot_hold" and frontier.kind("base") is None
    # FIPER's arms (issue 37) pair with the random arms of their kind: random{p}_hold, random{p}_pivot_hold
    assert frontier.kind("fiper") == "_hold" and frontier.kind("fiper_pivot_hold") == "_pivot_hold"
    assert frontier.family("fiper") == frontier.family("fiper_pivot_hold") == "FIPER"
    # the lower-rate regular schedules and their random-timing twins (issue 37) are one kind, the hold family
    assert frontier.kind("every3_pivot_hold") == frontier.kind("random_every3_pivot_hold") == "_pivot_hold"
    assert frontier.family("every4_pivot_hold") == "reference hold"
    assert frontier.family("random_every4_pivot_hold") == "random (blind)"
    # the extended hold pairs with its random-timing twin of the same extension, not with the shifted hold
    assert frontier.kind("every4_pivot_extend") == frontier.kind("random_every4_pivot_extend") == "_pivot_extend"
    assert frontier.family("every4_pivot_extend") == "extended hold"
    assert set(frontier._colours()) == {name for name, _ in frontier.FAMILIES}  # every family has its colour


def test_labels_rename_an_arm_in_the_named_folder_only(frontier, tmp_path):
    """`--label FOLDER:ensemble=alg1`: the STAC-triggered ensemble recorded as `ensemble` before 2026-12-16 is shown
    as `alg1`, while `ensemble` recorded in another folder (the recommended schedule) keeps its name."""
    old = write_run(tmp_path / "old", {"base": (10, 0), "ensemble": (11, 2)})
    new = write_run(tmp_path / "new", {"ensemble": (25, 12)})
    labels = parse_labels(["old:ensemble=alg1"])
    assert labels == {"old": {"ensemble": "alg1"}}
    data = frontier.load([old, new], labels)[TASK]
    assert sorted(data) == ["alg1", "base", "ensemble"]
    assert sum(r["success_once"] for r in data["alg1"].values()) == 11
    assert sum(r["success_once"] for r in data["ensemble"].values()) == 25
    assert frontier.family("ensemble") == "reference hold" and frontier.kind("ensemble") == "_hold"
    assert frontier.family("alg1") == "STAC per-step"
    with pytest.raises(SystemExit, match="RECORDED=SHOWN"):
        parse_labels(["ensemble"])


def test_matched_random_is_the_same_kind_control_at_the_arms_asks_per_replan(frontier, tmp_path, capsys):
    """`eve-report matched-random`: the FIPER arms' controls in docs/results.md come from their committed records
    (asks over ceil(length / 8) replans, on the 0.05 grid), and a crashed episode does not count."""
    from eve_gym.cli.report import main

    assert main(["matched-random", "docs/results/hold_PickCube-v1_qpos0.1", "fiper_pivot_hold"]) == 0
    assert main(["matched-random", "docs/results/steering_StackCube-v1_qpos0.1", "fiper_pivot_hold"]) == 0
    assert capsys.readouterr().out.split() == ["random0.15_pivot_hold", "random0.05_pivot_hold"]
    recs = [{"task": TASK, "arm": "fiper", "length": 40, "triggers": 3, "error": None},  # 3 asks / 5 replans
            {"task": TASK, "arm": "fiper", "length": 40, "triggers": 5, "error": "RuntimeError: boom"}]
    assert frontier.matched_random(recs, TASK, "fiper") == ("random0.6_hold", 0.6)  # fiper is the ensemble's kind
    assert frontier.matched_random([{**recs[0], "triggers": 0}], TASK, "fiper")[1] == 0.05  # never below the grid
    with pytest.raises(ValueError, match="no same-kind random arm"):
        frontier.matched_random(recs, TASK, "base")
    with pytest.raises(SystemExit):
        main(["matched-random", "docs/results/hold_PickCube-v1_qpos0.1", "no_such_arm"])
    assert "no 'no_such_arm' records" in capsys.readouterr().err
