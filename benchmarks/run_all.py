"""Runs every benchmark in this folder in one process group and prints their ratios (``make bench``)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHES = ["bench_sampling.py", "bench_verifiers.py", "bench_stac.py", "calibrate_controller_gain.py"]

if __name__ == "__main__":
    failed = []
    for name in BENCHES:
        print(f"\n=== {name}", flush=True)
        if subprocess.run([sys.executable, str(HERE / name)]).returncode != 0:
            failed.append(name)
    if failed:
        sys.exit(f"failed: {failed}")
