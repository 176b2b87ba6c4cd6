"""The figures prose templates read beyond one summary row (eve_gym/reporting/figures.py, the template options of
eve_gym/reporting/headline.py), each pinned on hand-made records and on the committed records the docs quote."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from eve_gym.reporting import figures, headline
from eve_gym.reporting.diagnose_phases import diagnose
from eve_gym.reporting.headline import Records, SpecError, render_template

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"
PRIM = "oracle-primitive"


def _rec(arm, eid, ok, log=(), label=None, seed=None):
    """One episode record: ``log`` a list of (phase, primitive's answer or None, z_nominal)."""
    return {
        "arm": arm,
        "task": "T",
        "episode_id": eid,
        "seed": 1000 + eid if seed is None else seed,
        "success_once": ok,
        "failure_label": label or ("ok" if ok else "fail"),
        "error": None,
        "extra": {
            "interventions": [
                {"replan": i, "phase": ph, "choice": {PRIM: c}, "reference": True, "z_nominal": z}
                for i, (ph, c, z) in enumerate(log)
            ]
        },
    }


#: base succeeds on 0 and 1; the steered arm rescues 2, loses 1, keeps 0 and fails 3 with its twin
RECORDS = [
    _rec("base", 0, True),
    _rec("base", 1, True),
    _rec("base", 2, False),
    _rec("base", 3, False),
    _rec("s", 0, True, [("pre-grasp", "Nudge Left", 0.2)]),
    _rec("s", 1, False, [("pre-grasp", "Nudge Left", 0.0), ("carry", "Nudge Right", 0.4)]),
    _rec("s", 2, True, [("pre-grasp", None, 0.1)]),
    _rec("s", 3, False, [("carry", "Nudge Left", 0.3), ("carry", None, 0.5)]),
]


def test_select_keeps_the_seed_and_episode_ranges():
    assert [r["episode_id"] for r in figures.select(RECORDS, seeds="1001-1002") if r["arm"] == "s"] == [1, 2]
    assert [r["episode_id"] for r in figures.select(RECORDS, episodes="3") if r["arm"] == "s"] == [3]
    assert figures.select(RECORDS) == RECORDS


def test_ends_and_first_count_by_phase_as_diagnose_phases_does():
    d = diagnose(RECORDS)[("T", "s")]
    assert figures.ends(d, "lost", "carry") == 1 and figures.ends(d, "lost", "pre-grasp") == 0
    assert figures.ends(d, "failed", None) == 1
    # episode 1's first intervention left the chunk unchanged (z 0): its first change is the carry one
    assert figures.first(d, "lost", "carry") == 1 and figures.first(d, "rescued", "pre-grasp") == 1


def test_mean_z_and_abstain_share_per_phase():
    d = diagnose(RECORDS)[("T", "s")]
    assert figures.mean_z(d, "carry") == pytest.approx((0.4 + 0.3 + 0.5) / 3)
    assert figures.abstain_share(d, "carry", PRIM) == pytest.approx(1 / 3)
    assert figures.abstain_share(d, "pre-grasp", PRIM) == pytest.approx(1 / 3)
    with pytest.raises(figures.FigureError, match="phase 'release'"):
        figures.mean_z(d, "release")


def test_answers_count_a_verifiers_choices_by_outcome_and_phase():
    assert figures.answers(RECORDS, "T", "s", PRIM, "Nudge Left") == 3
    assert figures.answers(RECORDS, "T", "s", PRIM, "Nudge Left", phase="carry") == 1
    assert figures.answers(RECORDS, "T", "s", PRIM, "*", outcome="lost") == 2
    assert figures.answers(RECORDS, "T", "s", PRIM, "*", outcome="not-lost") == 4  # abstentions count as calls
    assert figures.answers(RECORDS, "T", "s", PRIM, "Nudge Left", outcome="success") == 1


def test_figure_names_its_missing_options():
    with pytest.raises(figures.FigureError, match="outcome=..."):
        figures.figure("ends", RECORDS, "T", "s", {})
    assert figures.figure("answers", RECORDS, "T", "s", {"verifier": PRIM, "choice": "Nudge_Right"}) == "1"
    assert figures.figure("z", RECORDS, "T", "s", {"phase": "carry", "digits": "3"}) == "0.400"


def test_template_options_on_the_committed_records():
    """The figures the notes of docs/results.md quote, read with each kind of option."""
    rec = Records(RESULTS)
    light = "simpler_steering_PutCubeOnPlatePixels-v1_light0.5"
    assert (
        render_template(
            "{{rescued always_pivot_hold vs=always_pivot}}/{{lost always_pivot_hold vs=always_pivot}}, "
            "{{p always_pivot_hold vs=always_pivot}}",
            rec,
            light,
        )
        == "3/0, 0.25"
    )
    cross = "{{p steering_PickCube-v1_qpos0.1 cumulative_thr0.25 vs=frontier_PickCube-v1_qpos0.1:random0.65}}"
    assert render_template(cross, rec) == "0.36"  # paired across two folders by episode id
    ab = "ablations_PickCube-v1_qpos0.1"
    assert render_template("{{kn base episodes=0-39}} {{kn base seeds=1000-1039}} {{kn base}}", rec, ab) == (
        "23/40 23/40 39/75"
    )
    hold = "hold_PickCube-v1_qpos0.1"
    got = render_template(
        "{{gainshare always_pivot_hold of=steering_PickCube-v1_qpos0.1:always}} "
        "{{callshare always_pivot_hold of=steering_PickCube-v1_qpos0.1:always}} {{count base label=drop_failure}} "
        "{{calls always_pivot_hold digits=2}} {{failed always_pivot_hold}} {{k base}}/{{n base}}",
        rec,
        hold,
    )
    assert got == "86 27 7 6.49 17 51/100"
    stack = "steering_StackCube-v1_qpos0.1"
    got = render_template(
        "{{ends always_pivot outcome=lost phase=carry}} of {{lost always_pivot}}, {{z always_pivot phase=carry}}, "
        "{{abstain always_primitive phase=align verifier=oracle-primitive}} %",
        rec,
        stack,
    )
    assert got == "16 of 17, 0.41, 100 %"
    nominal = "simpler_steering_PutCubeOnPlatePixels-v1_nominal"
    assert render_template("{{answers ensemble verifier=oracle-primitive choice=Nudge_Right}}", rec, nominal) == "150"


def test_card_and_json_templates_read_the_committed_files():
    rec = Records(RESULTS)
    card = json.loads((ROOT / "eve_gym" / "checkpoints" / "PushCube-v1-flow" / "card.json").read_text())["eval"]
    assert render_template("{{card PushCube-v1-flow}}", rec) == f"{card['successes']}/{card['episodes']}"
    cal = json.loads((RESULTS / "calibration_PickCube-v1.json").read_text())
    want = cal["held_out"]["PickCube-v1@qpos0.2"]["stac_cumulative"]["mean_first_alarm_replan"]
    got = render_template(
        "{{json calibration_PickCube-v1.json held_out/PickCube-v1@qpos0.2/stac_cumulative/mean_first_alarm_replan"
        " digits=1}}",
        rec,
    )
    assert got == f"{want:.1f}"
    with pytest.raises(SpecError, match="no value at"):
        render_template("{{json calibration_PickCube-v1.json held_out/nowhere}}", rec)
    with pytest.raises(SpecError, match="no card"):
        render_template("{{card no-such-checkpoint}}", rec)


def test_a_malformed_option_is_one_line_error():
    rec = Records(RESULTS)
    with pytest.raises(SpecError, match="unknown option 'versus'"):
        render_template("{{kn always versus=base}}", rec, "steering_PickCube-v1_qpos0.1")
    with pytest.raises(SpecError, match="count wants label="):
        render_template("{{count always}}", rec, "steering_PickCube-v1_qpos0.1")
    with pytest.raises(SpecError, match="want outcome=..."):
        render_template("{{ends always}}", rec, "steering_PickCube-v1_qpos0.1")
    with pytest.raises(SpecError, match="gainshare wants of=ARM"):
        render_template("{{gainshare always}}", rec, "steering_PickCube-v1_qpos0.1")


def test_a_marker_names_a_table_or_a_prose_source(tmp_path):
    """A marker that is no table of the spec reads docs/results/prose/NAME.md; neither is a one-line error."""
    spec = headline.load_spec(RESULTS / "tables.json")
    rec = Records(RESULTS)
    assert headline.render_block("findings-hold", spec, rec).startswith("- **Ask one verifier")
    with pytest.raises(SpecError, match="no table of that name in the spec and no"):
        headline.render_block("no-such-block", spec, rec)


def test_guided_share_counts_interventions_per_replan_and_reads_the_committed_records():
    recs = [
        {"task": "T", "arm": "a", "length": 16, "interventions": 2, "error": None},  # 2 replans, both guided
        {"task": "T", "arm": "a", "length": 17, "interventions": 1, "error": None},  # 3 replans, one guided
        {"task": "T", "arm": "a", "length": 99, "interventions": 0, "error": "crash"},  # left out
        {"task": "T", "arm": "b", "length": 8, "interventions": 1, "error": None},
    ]
    assert figures.guided_share(recs, "T", "a", 8) == pytest.approx(3 / 5)
    assert figures.guided_share(recs, "T", "b", 8) == 1.0
    with pytest.raises(figures.FigureError, match="no 'c' episodes"):
        figures.guided_share(recs, "T", "c", 8)
    records = Records(RESULTS)
    # always_pivot_hold guides every replan (an ask or a held answer); its every-third-replan twin leaves gaps
    full = render_template("{{ guided hold_PickCube-v1_qpos0.1 always_pivot_hold rows=8 }}", records)
    every3 = render_template("{{ guided hold_PickCube-v1_qpos0.1 every3_pivot_hold rows=8 }}", records)
    assert full == "1.00" and 0.5 < float(every3) < 0.9
    with pytest.raises(SpecError, match="rows="):
        render_template("{{ guided hold_PickCube-v1_qpos0.1 always_pivot_hold }}", records)
