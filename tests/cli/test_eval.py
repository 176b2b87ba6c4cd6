"""eve-eval end to end: CLI smoke in a subprocess, resume, shard merge, calibration and eve-verify."""
from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from eve_gym.eval.config import EvalConfig
from eve_gym.eval.presets import ARMS
from eve_gym.runs import RunDirectory

pytestmark = [pytest.mark.sim, pytest.mark.slow]

TINY = EvalConfig(tasks=("PickCube-v1@qpos0.2",), arms=(ARMS["base"], ARMS["ensemble"]), episodes=2,
                  num_candidates=4, workers=1, audit=True)


def _run(cfg: EvalConfig) -> dict:
    from eve_gym.eval.evaluate import run_eval

    return run_eval(cfg, argv=["test"], progress=False)


def _outcomes(out: Path) -> dict:
    return {(r["arm"], r["episode_id"]): (r["success_once"], r["length"], r["failure_label"], r["interventions"])
            for r in RunDirectory(out).read_records()}


@pytest.mark.timeout(1000)  # above its subprocesses' own timeouts (900 s)
def test_cli_smoke_subprocess_prints_table(tmp_path):
    out = tmp_path / "smoke"
    proc = subprocess.run([sys.executable, "-m", "eve_gym.cli.eval", "--preset", "smoke", "--episodes", "1",
                           "--max-episode-steps", "24", "--out", str(out)], capture_output=True, text=True, timeout=900,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Wilson 95%" in proc.stdout and "always" in proc.stdout
    for name in ("manifest.json", "episodes.jsonl", "summary.json", "summary.txt"):
        assert (out / name).is_file(), name
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["episodes"] == 1 and "git_commit" in manifest
    assert manifest["config"]["max_episode_steps"] == 24  # --max-episode-steps replaces the task's horizon
    assert all(r["length"] <= 24 for r in RunDirectory(out).read_records())
    calls = list((out / "verifier_calls").rglob("verifier_calls.jsonl"))
    assert calls and calls[0].read_text().strip(), "the steered arm's verifier calls were not recorded"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """TINY run whole once (4 episodes, audited), read by the merge test and copied by the resume test."""
    out = tmp_path_factory.mktemp("tiny") / "whole"
    _run(dataclasses.replace(TINY, out=str(out)))
    return out


def test_resume_skips_exactly_the_recorded_episodes(tmp_path, tiny_run):
    cfg = dataclasses.replace(TINY, out=str(tmp_path / "run"))
    shutil.copytree(tiny_run, cfg.out)  # the whole run, made once for the module; this test cuts and resumes a copy
    run = RunDirectory(cfg.out)
    lines = run.episodes_path.read_text().splitlines()
    assert len(lines) == 4
    run.episodes_path.write_text("\n".join(lines[:3]) + "\n")  # as if the run died before the last episode
    before = {json.dumps(json.loads(x), sort_keys=True) for x in lines[:3]}
    _run(dataclasses.replace(cfg, resume=True))
    after = run.episodes_path.read_text().splitlines()
    assert len(after) == 4
    assert {json.dumps(json.loads(x), sort_keys=True) for x in after[:3]} == before


def test_merge_of_two_shards_equals_the_unsharded_run(tmp_path, tiny_run):
    from eve_gym.runs import merge_runs

    shards = []
    for k in range(2):  # the shards without the audit log (the records do not depend on it)
        s = dataclasses.replace(TINY, out=str(tmp_path / f"s{k}"), audit=False, shard_id=k, num_shards=2)
        _run(s)
        shards.append(s.out)
    stats = merge_runs(shards, tmp_path / "merged")
    assert stats["records"] == 4 and stats["conflicts"] == 0
    assert _outcomes(tmp_path / "merged") == _outcomes(tiny_run)


def test_calibrate_writes_thresholds_and_trigger_report(tmp_path):
    from eve_gym.eval.calibrate import CalibrateConfig, calibrate

    res = calibrate(CalibrateConfig(calib_episodes=2, eval_tasks=("PickCube-v1@qpos0.2",), eval_episodes=2,
                                    num_candidates=8, out=str(tmp_path)))
    thr = res["thresholds"]
    assert thr["per_step"] > 0 and thr["cumulative"] >= thr["per_step"]
    rep = res["held_out"]["PickCube-v1@qpos0.2"]
    assert rep["episodes"] == 2 and set(rep) >= {"stac_per_step", "stac_cumulative", "progress", "fixed_rate"}
    assert json.loads((tmp_path / "calibration.json").read_text())["thresholds"] == thr


def test_eve_verify_with_the_oracle_writes_overlays_and_messages(tmp_path):
    from eve_gym.cli.verify import VerifyArgs, verify_once

    msgs = verify_once(VerifyArgs(out=str(tmp_path), num_candidates=8, step=1, sensor_size=128))
    assert {m["verifier"] for m in msgs} == {"oracle-pivot", "oracle-primitive"}
    assert (tmp_path / "pivot_overlay.png").is_file() and (tmp_path / "camera.png").is_file()
    data = json.loads((tmp_path / "messages.json").read_text())
    assert all("oracle" in m["verifier"] for m in data["messages"])


@pytest.mark.vlm
def test_eve_verify_against_a_loopback_vlm_server(tmp_path):
    from eve_gym.cli.verify import VerifyArgs, verify_once
    from eve_gym.testing import ScriptedVLMServer

    with ScriptedVLMServer(replies=["valid"]) as server:
        msgs = verify_once(VerifyArgs(out=str(tmp_path), verifiers=("pivot", "primitive"),
                                      vlm_base_url=(server.base_url,), vlm_model="test-model",
                                      num_candidates=8, step=1, sensor_size=128))
        assert len(server.requests) == 2
    assert {m["verifier"] for m in msgs} == {"pivot", "primitive"}
    assert all(m["parse_status"] in ("ok", "repaired") for m in msgs), msgs
    assert (tmp_path / "pivot_sent.png").is_file()
