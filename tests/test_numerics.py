"""Pinned CPU numerics (eve_gym/numerics.py): records do not depend on the CPU's own kernel choice."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from eve_gym.numerics import OPT_OUT, PINNED, numerics_report, pin_cpu_numerics
from eve_gym.runs import RunDirectory, build_manifest

ROOT = Path(__file__).resolve().parents[1]
#: settings that stand for another CPU: ATen's, MKL's and oneDNN's lowest kernel levels (what a machine without
#: AVX2 runs), in place of this machine's own
OTHER_CPU = {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE", "ONEDNN_MAX_CPU_ISA": "SSE41"}
#: record fields that are not a function of the inputs (timings)
TIMINGS = ("latency", "wall_s")


def _env(**overrides: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in (*PINNED, OPT_OUT)}
    env.update(overrides)
    return env


def _capability(env: dict[str, str]) -> str:
    code = "import eve_gym, torch; torch.zeros(3).sum(); print(torch.backends.cpu.get_cpu_capability())"
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout.strip()


def test_the_test_session_runs_pinned():
    report = numerics_report()
    assert report["pinned"] and report["env"]["ATEN_CPU_CAPABILITY"] == "avx2"
    assert report["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()


def test_pin_overrides_another_cpus_settings_in_a_fresh_process():
    pinned = _capability(_env(**OTHER_CPU))
    assert pinned == torch.backends.cpu.get_cpu_capability()  # what this (pinned) session runs
    assert _capability(_env(**OTHER_CPU, EVE_NATIVE_NUMERICS="1")) == "DEFAULT"  # the opt-out keeps them


def test_pin_sets_every_variable_and_the_opt_out_sets_none():
    env = dict(OTHER_CPU)
    assert pin_cpu_numerics(env) and env == PINNED
    env = {"EVE_NATIVE_NUMERICS": "true", **OTHER_CPU}
    assert not pin_cpu_numerics(env) and env == {"EVE_NATIVE_NUMERICS": "true", **OTHER_CPU}


def test_the_manifest_records_the_numerics():
    m = build_manifest({}, argv=["eve-eval"], seeds=[0])
    assert m["numerics"]["pinned"] is True
    assert m["numerics"]["env"]["MKL_CBWR"] == "AVX2" and m["numerics"]["torch_cpu_capability"]


def _records(tmp_path: Path, name: str, env: dict[str, str]) -> list[dict]:
    out = tmp_path / name
    cmd = [
        sys.executable,
        "-m",
        "eve_gym.cli.eval",
        "--tasks",
        "PickCube-v1",
        "--arms",
        "base",
        "always",
        "--episodes",
        "1",
        "--seed",
        "1001",
        "--num-candidates",
        "8",
        "--max-episode-steps",
        "40",
        "--workers",
        "1",
        "--out",
        str(out),
    ]
    subprocess.run(cmd, env=env, cwd=ROOT, check=True, capture_output=True, text=True, timeout=400)
    recs = sorted(RunDirectory(out).read_records(), key=lambda r: r["arm"])
    assert [r["arm"] for r in recs] == ["always", "base"] and all(r["error"] is None for r in recs)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["numerics"]["pinned"] == (env.get(OPT_OUT) != "1")
    return [{k: v for k, v in r.items() if k not in TIMINGS} for r in recs]


@pytest.mark.sim
@pytest.mark.slow
def test_records_are_the_same_whatever_the_cpus_own_kernels(tmp_path):
    """PickCube-v1 seed 1001 (K = 8, 40 steps), unsteered and steered (oracle, every replan), in three processes:
    this machine's settings and another CPU's (OTHER_CPU) give the same records under the pin; without the pin
    another CPU's kernels give other records (returns and STAC scores differ in their last digits; over the full
    150 steps the base episode ends cant_grasp instead of too_slow on this project's machines), which is what the
    pin protects against."""
    here = _records(tmp_path, "here", _env())
    other = _records(tmp_path, "other", _env(**OTHER_CPU))
    assert other == here
    unpinned = _records(tmp_path, "unpinned", _env(**OTHER_CPU, EVE_NATIVE_NUMERICS="1"))
    if torch.backends.cpu.get_cpu_capability() != "DEFAULT":  # a CPU without AVX2 runs the lowest level anyway
        assert unpinned != here
