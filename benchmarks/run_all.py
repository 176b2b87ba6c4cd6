"""Runs every benchmark in this folder in one process group and prints their ratios (``make bench``)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHES = ["bench_sampling.py", "bench_verifiers.py", "bench_stac.py", "calibrate_controller_gain.py",
           "bench_steering.py", "bench_throughput.py", "bench_remote.py"]
# These write their figures to OUT/<name>.json; report.py turns them into results.json and README.md's table.
JSON = {"bench_sampling.py", "bench_verifiers.py", "bench_steering.py", "bench_throughput.py"}
OUT = HERE.parent / "outputs" / "bench"

if __name__ == "__main__":
    failed = []
    for name in JSON:  # a figure left over from an earlier run must not be reported as this run's
        (OUT / f"{Path(name).stem}.json").unlink(missing_ok=True)
    for name in BENCHES:
        print(f"\n=== {name}", flush=True)
        extra = ["--json", str(OUT / f"{Path(name).stem}.json")] if name in JSON else []
        if subprocess.run([sys.executable, str(HERE / name), *extra]).returncode != 0:
            failed.append(name)
    print("\n=== report.py", flush=True)
    subprocess.run([sys.executable, str(HERE / "report.py"), str(OUT)], check=False)
    if failed:
        sys.exit(f"failed: {failed}")
