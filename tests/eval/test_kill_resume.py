"""kill -9 during eve-eval, then --resume: no episode lost or duplicated, the summary of an uninterrupted run."""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from eve_gym.runs import without_timings

pytestmark = [pytest.mark.sim, pytest.mark.slow]

ARGS = ["--preset", "smoke", "--arms", "base", "--episodes", "2", "--num-candidates", "4"]
#: the four eve-eval processes share one budget inside the per-test cap (setup.cfg's `timeout = 600`), so that a
#: hung one fails here with its stderr, not in pytest-timeout; ~1 min in all on a loaded 2-core machine
BUDGET_S = 510.0


class _Budget:
    """Seconds left of one deadline for the whole test: each wait gets what the ones before it left."""

    def __init__(self, seconds: float) -> None:
        self.deadline = time.monotonic() + seconds

    def left(self) -> float:
        return max(0.0, self.deadline - time.monotonic())

    def finish(self, proc: subprocess.Popen) -> tuple[int, str]:
        """``proc``'s exit code and stderr; killed (and the test failed with its stderr) past the deadline."""
        try:
            _, err = proc.communicate(timeout=self.left())
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
            pytest.fail(f"eve-eval ran past the test's {BUDGET_S:g} s budget: {err[-2000:]}")
        return proc.returncode, err


def _cli(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "eve_gym.cli.eval", *ARGS, "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)


def _records(out: Path) -> list[dict]:
    lines = (out / "episodes.jsonl").read_text().splitlines()
    return [without_timings(json.loads(x)) for x in lines]


def _measured(out: Path) -> dict:
    """summary.json without what depends on timings."""
    s = json.loads((out / "summary.json").read_text())
    return {t: {a: {k: v for k, v in e.items() if k != "cost"} for a, e in arms.items()}
            for t, arms in s["per_task"].items()}


def test_kill_9_then_resume_equals_an_uninterrupted_run(tmp_path):
    ref, run = tmp_path / "ref", tmp_path / "run"
    budget = _Budget(BUDGET_S)
    code, err = budget.finish(_cli(ref))
    assert code == 0, err[-2000:]

    proc = _cli(run)
    episodes = run / "episodes.jsonl"
    while not (episodes.exists() and episodes.read_text().count("\n") >= 1):
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        if budget.left() == 0:
            proc.kill()
            pytest.fail(f"no record within the test's {BUDGET_S:g} s budget: {proc.communicate()[1][-2000:]}")
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)  # reaped at once after SIGKILL; with the budget, 540 s of the 600 s cap
    assert proc.returncode == -signal.SIGKILL
    killed = _records(run)
    assert 1 <= len(killed) < 2 or (len(killed) == 2 and pytest.skip("the run finished before the kill"))
    # a crash mid-write leaves half a line behind: --resume must cut it and rerun that episode
    with open(episodes, "a") as f:
        f.write('{"arm": "base", "task": "PickCube-v1@qpos0.2", "episode_id": 1, "se')

    code, err = budget.finish(_cli(run))
    assert code == 2 and "already holds results" in err

    code, err = budget.finish(_cli(run, "--resume"))
    assert code == 0, err[-2000:]
    assert "repaired a half-written last line" in err
    got = _records(run)
    keys = [(r["arm"], r["task"], r["episode_id"]) for r in got]
    assert len(keys) == len(set(keys)) == 2, keys  # nothing lost, nothing twice
    assert got[: len(killed)] == killed  # what was recorded before the kill is kept as it was
    key = lambda r: (r["arm"], r["task"], r["episode_id"])  # noqa: E731
    assert sorted(got, key=key) == sorted(_records(ref), key=key)
    assert _measured(run) == _measured(ref)


def test_half_written_last_line_is_repaired_and_logged(tmp_path, caplog):
    from eve_gym.runs import RunDirectory, make_record

    run = RunDirectory(tmp_path)
    run.write_manifest({"seeds": [0, 1]})
    run.append(make_record(arm="base", task="T", episode_id=0, seed=0))
    # a cut write that happens to be valid JSON is still half a line: it has no newline
    with open(run.episodes_path, "a") as f:
        f.write(json.dumps(make_record(arm="base", task="T", episode_id=1, seed=1)))
    assert run.done_keys() == {("base", "T", 0)}
    with caplog.at_level(logging.WARNING, logger="eve_gym.runs"):
        dropped = RunDirectory(tmp_path).repair()
    assert dropped > 0 and "repaired a half-written last line" in caplog.text
    assert run.episodes_path.read_text().endswith("\n") and len(run.read_records()) == 1
