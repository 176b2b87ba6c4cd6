"""scripts/gpu_check.sh: its CPU-side part (--dry-run: the same measuring code on the CPU backend)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_check_refuses_a_machine_without_cuda(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        from gpu_check import main
    finally:
        sys.path.pop(0)
    assert main(["--out", str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()


@pytest.mark.sim
@pytest.mark.slow
def test_gpu_check_dry_run_measures_both_arms(tmp_path):
    out = tmp_path / "gpu_check.json"
    env = {**os.environ, "PYTHON": sys.executable}
    proc = subprocess.run(
        ["bash", str(ROOT / "scripts" / "gpu_check.sh"), "--dry-run", str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = json.loads(out.read_text())
    assert data["dry_run"] and data["sim_backend"] == "cpu"
    cells = {(r["arm"], r["num_envs"]): r for r in data["rows"]}
    assert set(cells) == {("base", 1), ("always", 1), ("base", 2), ("always", 2)}
    for r in cells.values():
        assert not r["errors"], r
        assert r["replans"] > 0 and r["replan_s_median"] > 0 and r["episodes_per_s"] > 0
    assert "steered" in proc.stdout and "per replan" in proc.stdout
