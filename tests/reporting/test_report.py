"""Tests for eve_gym.reporting.report and eve_gym.reporting.sankey on a small hand-computed paired set."""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest
from matplotlib import image as mpimg

from eve_gym.reporting.report import (
    ERROR_LABEL,
    failure_mode_table,
    format_table,
    is_success,
    label_is_success,
    outcome_label,
    summarize,
    write_report,
)
from eve_gym.reporting.sankey import sankey_counts, write_sankey_html, write_sankey_png
from eve_gym.runs import RunDirectory, make_record
from eve_gym.stats import wilson_interval

# Ten paired episodes of task "T". Episode 9 of "eve" says success_once but crashed: a failure.
BASE_OK = [1, 1, 1, 0, 0, 0, 0, 0, 0, 0]
EVE_OK = [1, 1, 0, 1, 1, 1, 1, 0, 0, 1]
BASE_LABELS = ["straightforward_success"] * 3 + ["drop_failure"] * 4 + ["cant_grasp_failure"] * 3
EVE_LABELS = [
    "straightforward_success",
    "winding_success",
    "drop_failure",
    "straightforward_success",
    "straightforward_success",
    "winding_success",
    "winding_success",
    "drop_failure",
    "cant_grasp_failure",
    "straightforward_success",
]
# base stac_max: successes 0.1, 0.2, 0.3; failures 0.25, 0.5, ..., 0.9 and one NaN (left out).
BASE_STAC_MAX = [0.1, 0.2, 0.3, 0.25, 0.5, 0.6, 0.7, 0.8, 0.9, float("nan")]
# base stac_cum: successes 1, 2, 3; failures 3 (a tie), 4, ..., 9.
BASE_STAC_CUM = [1.0, 2.0, 3.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]


def paired_records() -> list[dict]:
    records = []
    for i in range(10):
        records.append(
            make_record(
                arm="base",
                task="T",
                episode_id=i,
                seed=i,
                success_once=bool(BASE_OK[i]),
                success_at_end=bool(BASE_OK[i]) and i != 0,
                length=10 * (i + 1),
                failure_label=BASE_LABELS[i],
                stac_max=BASE_STAC_MAX[i],
                stac_cum=BASE_STAC_CUM[i],
                triggers=i % 2,
                latency={"total_s": float(i + 1)},
                wall_s=2.0,
            )
        )
    for i in range(10):
        records.append(
            make_record(
                arm="eve",
                task="T",
                episode_id=i,
                seed=i,
                success_once=bool(EVE_OK[i]),
                success_at_end=bool(EVE_OK[i]),
                length=20,
                failure_label=EVE_LABELS[i],
                stac_max=0.1 * i,
                stac_cum=0.2 * i,
                triggers=2,
                interventions=i % 3,
                verifier_calls=4,
                abstentions=1 if i < 2 else 0,
                fallbacks=1 if i == 5 else 0,
                diverged=1 if i == 7 else 0,
                latency={"total_s": 10.0 * (i + 1), "verify_s": 1.0},
                wall_s=float(i),
                error="RuntimeError: boom" if i == 9 else None,
            )
        )
    return records


@pytest.fixture
def summary():
    return summarize(paired_records())


def test_is_success_and_outcome_label_of_crash():
    crashed = make_record(arm="a", task="T", episode_id=0, seed=0, success_once=True, error="x")
    assert not is_success(crashed) and outcome_label(crashed) == ERROR_LABEL
    ok = make_record(
        arm="a", task="T", episode_id=0, seed=0, success_once=True, failure_label="winding_success"
    )
    assert is_success(ok) and outcome_label(ok) == "winding_success"


@pytest.mark.parametrize(
    ("label", "expected"),
    [
        ("dubious_success", True),
        ("drop_failure", False),
        ("error", False),
        ("unknown", False),
        ("success", True),
    ],
)
def test_label_is_success(label, expected):
    assert label_is_success(label) is expected


def test_summarize_success_counts_and_wilson(summary):
    base = summary["per_task"]["T"]["base"]["success"]
    eve = summary["per_task"]["T"]["eve"]["success"]
    assert (base["k"], base["n"], base["rate"]) == (3, 10, 0.3)
    # the crashed episode 9 measured nothing: it is not in k/n (neither a success nor a failure)
    assert (eve["k"], eve["n"], eve["rate"]) == (6, 9, 6 / 9)
    assert (base["ci_low"], base["ci_high"]) == wilson_interval(3, 10)
    assert (eve["ci_low"], eve["ci_high"]) == wilson_interval(6, 9)
    assert base["success_at_end_rate"] == pytest.approx(0.2)
    assert eve["success_at_end_rate"] == pytest.approx(6 / 9)
    assert base["mean_length"] == pytest.approx(55.0) and eve["mean_length"] == 20.0
    assert base["errors"] == 0 and eve["errors"] == 1


def test_summarize_paired_mcnemar(summary):
    assert summary["per_task"]["T"]["base"]["paired"] is None
    paired = summary["per_task"]["T"]["eve"]["paired"]
    # rescued: episodes 3-6 (base failed, eve succeeded); lost: episode 2. Under H0 rescued ~ B(5, 1/2):
    # p = 2 * P(X >= 4) = 2 * (5 + 1) / 32 = 0.375.
    # the pair of the crashed episode 9 is dropped
    assert (paired["rescued"], paired["lost"], paired["n_pairs"]) == (4, 1, 9)
    assert paired["p_value"] == pytest.approx(0.375, abs=1e-12)
    assert paired["diff"] == pytest.approx(6 / 9 - 3 / 9)
    assert paired["seed_mismatches"] == 0


def test_summarize_failure_modes(summary):
    assert summary["per_task"]["T"]["base"]["failure_modes"] == {
        "straightforward_success": 3,
        "drop_failure": 4,
        "cant_grasp_failure": 3,
    }
    assert summary["per_task"]["T"]["eve"]["failure_modes"] == {
        "straightforward_success": 3,
        "winding_success": 3,
        "drop_failure": 2,
        "cant_grasp_failure": 1,
        "error": 1,
    }
    # successes first, then failures by count, then crashes
    assert list(summary["per_task"]["T"]["eve"]["failure_modes"]) == [
        "straightforward_success",
        "winding_success",
        "drop_failure",
        "cant_grasp_failure",
        "error",
    ]


def test_summarize_cost(summary):
    base = summary["per_task"]["T"]["base"]["cost"]
    eve = summary["per_task"]["T"]["eve"]["cost"]
    assert base["triggers"] == 0.5 and base["interventions"] == 0.0 and base["wall_s"] == 2.0
    # total_s = 1..10: p50 = 5.5, p90 = 9 + 0.1 * (10 - 9) = 9.1 (linear interpolation)
    assert base["total_s_p50"] == pytest.approx(5.5) and base["total_s_p90"] == pytest.approx(9.1)
    assert eve["interventions"] == pytest.approx((0 + 1 + 2) * 3 / 10 + 0)  # i % 3 over 0..9 sums to 9
    assert eve["verifier_calls"] == 4.0 and eve["triggers"] == 2.0
    assert eve["abstentions"] == pytest.approx(0.2)
    assert eve["fallbacks"] == pytest.approx(0.1) and eve["diverged"] == pytest.approx(0.1)
    assert eve["wall_s"] == pytest.approx(4.5)
    assert eve["total_s_p50"] == pytest.approx(55.0) and eve["total_s_p90"] == pytest.approx(91.0)
    assert eve["latency_mean"]["verify_s"] == 1.0 and eve["latency_mean"]["sample_s"] == 0.0


def test_summarize_trigger_quality_auroc(summary):
    q = summary["per_task"]["T"]["base"]["trigger_quality"]
    # stac_max: 6 finite failures vs 3 successes; 0.25 beats 2 of 3, the others all 3: 17 / 18.
    assert q["auroc_stac_max"] == pytest.approx(17 / 18) and q["n_stac_max"] == 9
    # stac_cum: 7 failures vs 3 successes; the tie 3 vs 3 counts 1/2: (2.5 + 6 * 3) / 21.
    assert q["auroc_stac_cum"] == pytest.approx(20.5 / 21) and q["n_stac_cum"] == 10
    eve = summary["per_task"]["T"]["eve"]["trigger_quality"]
    assert eve["errors"] == 1 and eve["n_stac_max"] == 9  # the crashed episode is left out
    # eve, finite and not crashed: failures at i = 2, 7, 8; scores 0.1 * i; successes 0, 1, 3, 4, 5, 6
    # pairs won: 2 beats {0, 1}; 7 and 8 beat all 6 -> (2 + 6 + 6) / 18
    assert eve["auroc_stac_max"] == pytest.approx(14 / 18)


def test_summarize_is_json_serialisable_and_ordered():
    records = paired_records()
    other = [
        make_record(arm=arm, task="A-v1", episode_id=0, seed=0, success_once=True)
        for arm in ("eve", "base", "zz")
    ]
    s = summarize(other + records)
    assert s["tasks"] == ["A-v1", "T"]
    assert s["arms"] == ["eve", "base", "zz"]
    assert list(s["per_task"]["T"]) == ["eve", "base"]
    back = json.loads(json.dumps(s, allow_nan=True))
    assert back["per_task"]["T"]["eve"]["paired"]["rescued"] == 4
    assert math.isnan(back["per_task"]["A-v1"]["base"]["trigger_quality"]["auroc_stac_max"])


def test_summarize_without_base_arm_has_no_pairs():
    records = [r for r in paired_records() if r["arm"] == "eve"]
    s = summarize(records)
    assert s["per_task"]["T"]["eve"]["paired"] is None
    assert "—" in format_table(s)


def test_summarize_counts_duplicates_once(caplog):
    records = paired_records()
    dup = dict(records[3], success_once=True)
    with caplog.at_level(logging.WARNING, logger="eve_gym.reporting.report"):
        s = summarize([*records, dup])
    assert s["per_task"]["T"]["base"]["success"]["k"] == 3 and s["num_records"] == 21
    assert "duplicate record" in caplog.text


def test_format_table_contains_numbers_and_warning(summary):
    table = format_table(summary)
    lines = table.splitlines()
    for piece in ("3/10", "6/9 (+1 errored)", "0.300", "0.667", "+0.333", "0.3750", "4/1", "0.90", "4.00", "4.5"):
        assert piece in table, piece
    low, high = wilson_interval(6, 9)
    assert f"[{low:.3f}, {high:.3f}]" in table
    assert lines[-1].startswith("WARNING") and "under-powered: n < 75 per arm" in lines[-1]
    assert len({len(line) for line in lines[:-1]}) == 1  # every table line has the same width
    assert lines[0].split(" | ")[0].strip() == "task" and "McNemar p" in lines[0]


def test_format_table_no_warning_at_75():
    records = [
        make_record(arm=arm, task="T", episode_id=i, seed=i, success_once=i % 2 == 0)
        for arm in ("base", "eve")
        for i in range(75)
    ]
    table = format_table(summarize(records))
    assert "under-powered" not in table and "38/75" in table


def test_failure_mode_table(summary):
    text = failure_mode_table(summary)
    assert text.splitlines()[0] == "task: T"
    rows = {
        line.split("|")[0].strip(): [c.strip() for c in line.split("|")[1:]] for line in text.splitlines()[1:]
    }
    assert rows["label"] == ["base", "eve"]
    assert rows["drop_failure"] == ["4", "2"]
    assert rows["winding_success"] == ["0", "3"]
    assert rows["error"] == ["0", "1"]
    assert rows["total"] == ["10", "10"]


def test_sankey_counts_pairs_by_episode():
    counts = sankey_counts(paired_records(), "T", "base", "eve")
    assert counts == {
        ("straightforward_success", "straightforward_success"): 1,
        ("straightforward_success", "winding_success"): 1,
        ("straightforward_success", "drop_failure"): 1,
        ("drop_failure", "straightforward_success"): 2,
        ("drop_failure", "winding_success"): 2,
        ("cant_grasp_failure", "drop_failure"): 1,
        ("cant_grasp_failure", "cant_grasp_failure"): 1,
        ("cant_grasp_failure", "error"): 1,
    }
    assert sum(counts.values()) == 10


def test_sankey_counts_only_paired_and_task():
    records = paired_records()
    records = [r for r in records if not (r["arm"] == "eve" and r["episode_id"] < 3)]
    records.append(make_record(arm="eve", task="Other", episode_id=0, seed=0))
    counts = sankey_counts(records, "T", "base", "eve")
    assert sum(counts.values()) == 7
    assert sankey_counts(records, "missing", "base", "eve") == {}


def _assert_png_drawn(path):
    img = mpimg.imread(str(path))
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    rgb = img[..., :3]
    assert float(rgb.std()) > 0.05  # not blank
    r, g = rgb[..., 0], rgb[..., 1]
    assert np.any(g > r + 0.2) and np.any(r > g + 0.2)  # green successes and red failures


def test_write_sankey_html_and_png(tmp_path):
    counts = sankey_counts(paired_records(), "T", "base", "eve")
    html = write_sankey_html(counts, tmp_path / "s.html", "T: base to eve", from_arm="base", to_arm="eve")
    text = html.read_text()
    assert html.stat().st_size > 100_000  # plotly.js inlined
    assert 'src="https://cdn' not in text
    assert "T: base to eve" in text and "eve: winding_success (3)" in text
    png = write_sankey_png(counts, tmp_path / "s.png", "T: base to eve", from_arm="base", to_arm="eve")
    assert png.stat().st_size > 10_000
    _assert_png_drawn(png)


def test_write_sankey_empty_counts(tmp_path):
    write_sankey_html({}, tmp_path / "e.html", "empty")
    write_sankey_png({}, tmp_path / "e.png", "empty")
    assert (tmp_path / "e.html").stat().st_size > 0
    assert mpimg.imread(str(tmp_path / "e.png")).ndim == 3


def test_write_report_from_run_directory(tmp_path):
    run = RunDirectory(tmp_path / "run")
    run.write_manifest({"seeds": list(range(10))})
    for r in paired_records():
        run.append(r)
    summary = write_report(run.out_dir)
    on_disk = json.loads(run.summary_path.read_text())
    assert json.dumps(on_disk, allow_nan=True) == json.dumps(summary, allow_nan=True)
    text = (run.out_dir / "summary.txt").read_text()
    assert "6/9" in text and "under-powered" in text and "task: T" in text
    html = run.out_dir / "sankey" / "T__base_to_eve.html"
    png = run.out_dir / "sankey" / "T__base_to_eve.png"
    assert html.stat().st_size > 100_000
    _assert_png_drawn(png)


def test_write_report_with_given_records_skips_tasks_without_base(tmp_path):
    records = [*paired_records(), make_record(arm="eve", task="Solo/v1", episode_id=0, seed=0)]
    summary = write_report(tmp_path, records)
    assert summary["per_task"]["Solo/v1"]["eve"]["paired"] is None
    assert sorted(p.name for p in (tmp_path / "sankey").iterdir()) == [
        "T__base_to_eve.html",
        "T__base_to_eve.png",
    ]


def test_write_report_keeps_dotted_task_names_in_sankey_file_names(tmp_path):
    run = RunDirectory(tmp_path)
    run.write_manifest({"config": {}})
    for arm, ok in (("base", False), ("eve", True)):
        run.append(make_record(arm=arm, task="PickCube-v1@qpos0.2", episode_id=0, seed=0, success_once=ok,
                               failure_label="straightforward_success" if ok else "cant_grasp_failure"))
    write_report(tmp_path)
    names = sorted(p.name for p in (tmp_path / "sankey").iterdir())
    assert names == ["PickCube-v1_qpos0.2__base_to_eve.html", "PickCube-v1_qpos0.2__base_to_eve.png"]


def test_write_report_without_plotly_draws_the_png_and_says_how_to_get_the_html(tmp_path, monkeypatch, caplog):
    """plotly is the optional `report` extra: without it the Sankey PNG is still drawn and a warning names the fix."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "plotly" else real(name, *a))
    run = RunDirectory(tmp_path)
    run.write_manifest({"config": {}})
    for arm, ok in (("base", False), ("eve", True)):
        run.append(make_record(arm=arm, task="T", episode_id=0, seed=0, success_once=ok,
                               failure_label="straightforward_success" if ok else "cant_grasp_failure"))
    with caplog.at_level("WARNING"):
        write_report(tmp_path)
    assert sorted(p.name for p in (tmp_path / "sankey").iterdir()) == ["T__base_to_eve.png"]
    assert "eve_gym[report]" in caplog.text
