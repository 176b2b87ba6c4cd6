"""A full disk stops the run with one line (exit 1), leaves every record whole, and --resume completes it.

On a real small filesystem (a tmpfs the test mounts: CI runs as root) and, so that the protection is
tested where mounting is refused, with ENOSPC injected at the OS call.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from eve_gym.runs import DiskFull, RunDirectory, make_record, without_timings, write_file_atomic


def _enospc(*a, **k):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _half_then_full(monkeypatch):
    """os.write writes half of what it is given, then the next call finds the disk full."""
    real, calls = os.write, []

    def write(fd, data):
        calls.append(1)
        if len(calls) == 1:
            return real(fd, bytes(data[: max(1, len(data) // 2)]))
        _enospc()

    monkeypatch.setattr(os, "write", write)


# ------------------------------------------------------------------ ENOSPC at the OS call
def test_a_line_cut_by_a_full_disk_is_removed_and_one_line_raised(tmp_path, monkeypatch):
    run = RunDirectory(tmp_path)
    run.write_manifest({})
    run.append(make_record(arm="base", task="T", episode_id=0, seed=0))
    before = run.episodes_path.read_bytes()
    _half_then_full(monkeypatch)
    with pytest.raises(DiskFull, match=r"no space left on the device of .*episodes\.jsonl.*--resume") as exc:
        run.append(make_record(arm="base", task="T", episode_id=1, seed=1))
    assert "\n" not in str(exc.value)
    assert run.episodes_path.read_bytes() == before  # no half line
    monkeypatch.undo()
    run.append(make_record(arm="base", task="T", episode_id=1, seed=1))  # space again: appends go on
    assert [r["episode_id"] for r in run.read_records()] == [0, 1]


def test_an_atomic_write_on_a_full_disk_leaves_the_old_file_and_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "summary.json"
    path.write_text("old")
    monkeypatch.setattr(os, "fsync", _enospc)
    with pytest.raises(DiskFull, match="summary.json"):
        write_file_atomic(path, b"new")
    assert path.read_text() == "old" and sorted(os.listdir(tmp_path)) == ["summary.json"]


def test_an_audit_line_on_a_full_disk_raises_and_leaves_no_half_line(tmp_path, monkeypatch):
    from eve_gym.verifiers.audit import AuditLog
    from eve_gym.verifiers.base import VerifierOutput

    log = AuditLog(tmp_path)
    out = VerifierOutput(verifier="pivot", trajectory=None, choice=1)
    log.record(out)
    before = log.calls_path.read_bytes()
    _half_then_full(monkeypatch)
    with pytest.raises(DiskFull):
        log.record(out)
    assert log.calls_path.read_bytes() == before


def test_a_video_or_audit_image_on_a_full_disk_raises_instead_of_being_dropped(tmp_path, monkeypatch):
    from eve_gym.eval.runner import _write_video
    from eve_gym.verifiers.audit import AuditLog
    from eve_gym.verifiers.base import VerifierOutput

    monkeypatch.setattr(os, "fsync", _enospc)
    with pytest.raises(DiskFull, match="ep0.mp4"):
        _write_video([np.zeros((32, 32, 3), np.uint8)] * 3, str(tmp_path / "videos" / "ep0.mp4"))
    assert not any((tmp_path / "videos").iterdir())  # no half video
    with pytest.raises(DiskFull, match=r"\.png"):
        AuditLog(tmp_path / "audit").record(
            VerifierOutput(verifier="pivot", trajectory=None, choice=1, image_sent=np.zeros((8, 8, 3), np.uint8))
        )


def test_a_full_disk_inside_an_episode_stops_the_run_instead_of_an_error_record(tmp_path, monkeypatch):
    """run_episode records an env's exception, but a full disk is no fact about the episode: it is raised."""
    from eve_gym.eval import worker  # the worker builds each (task, arm) runtime
    from eve_gym.eval.config import EvalConfig
    from eve_gym.eval.evaluate import run_eval
    from eve_gym.eval.presets import ARMS

    class Env:
        def reset(self, **k):
            _enospc()

        def close(self):
            pass

    class FullDisk:
        def __init__(self, *a, **k):
            self.cfg, self.arm, self.task_name, self.env = EvalConfig(), ARMS["base"], "T", Env()

        def close(self):
            pass

    monkeypatch.setattr(worker, "ArmRuntime", FullDisk)
    cfg = EvalConfig(tasks=("PickCube-v1",), arms=(ARMS["base"],), episodes=2, out=str(tmp_path / "run"))
    with pytest.raises(DiskFull):
        run_eval(cfg, argv=["test"], progress=False)
    assert RunDirectory(cfg.out).read_records() == []  # no error record for an episode that was not measured


# ------------------------------------------------------------------ a real full filesystem
ARGS = ["--preset", "smoke", "--episodes", "2", "--num-candidates", "4", "--max-episode-steps", "24", "--videos", "1"]


def _cli(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "eve_gym.cli.eval", *ARGS, "--out", str(out), *extra],
        capture_output=True,
        text=True,
        timeout=1200,
        stdin=subprocess.DEVNULL,
    )


def _records(out: Path) -> dict:
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    return {(r["arm"], r["task"], r["episode_id"]): without_timings(r) for r in rows}


def _pages(folder: Path) -> int:
    """Bytes a tmpfs needs for the files the episodes write (whole 4 KiB pages): records, videos, audit files."""
    written = [
        folder / "manifest.json",
        folder / "episodes.jsonl",
        *(folder / "videos").rglob("*"),
        *(folder / "verifier_calls").rglob("*"),
    ]
    return sum(-(-p.stat().st_size // 4096) * 4096 for p in written if p.is_file())


def _pages_all(folder: Path) -> int:
    return sum(-(-p.stat().st_size // 4096) * 4096 for p in folder.rglob("*") if p.is_file())


@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    mnt.mkdir()
    mounted = []

    def mount(size: int) -> Path:
        opts = f"size={size}" if not mounted else f"remount,size={size}"
        p = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(mnt)], capture_output=True, text=True)
        if p.returncode != 0:
            pytest.skip(
                f"cannot mount a tmpfs here ({p.stderr.strip() or p.returncode}); the ENOSPC injection "
                "tests above still cover the protection"
            )
        mounted.append(size)
        return mnt

    yield mount
    if mounted:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.timeout(2400)  # three eve-eval runs of the smoke preset
def test_a_run_on_a_full_filesystem_stops_whole_then_resumes_to_the_uninterrupted_records(tmp_path, small_disk):
    ref = tmp_path / "ref"
    done = _cli(ref)
    assert done.returncode == 0, done.stderr[-2000:]
    need = _pages(ref)
    disk = small_disk(need // 2)  # room for about half of what the episodes write (records, videos, audit files)
    out = disk / "run"
    full = _cli(out)
    assert full.returncode == 1, full.stderr[-3000:]
    last = full.stderr.strip().splitlines()[-1]
    assert last.startswith("eve-eval: error: no space left on the device") and "--resume" in last, last
    assert "Traceback" not in full.stderr
    text = (out / "episodes.jsonl").read_text() if (out / "episodes.jsonl").exists() else ""
    assert text == "" or text.endswith("\n")  # no half line
    kept = _records(out) if text else {}
    assert len(kept) < len(_records(ref)) and not any(r["error"] for r in kept.values())

    small_disk(need * 4 + _pages_all(ref))  # space freed
    resumed = _cli(out, "--resume")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    got = _records(out)
    assert got == _records(ref)  # the records of an uninterrupted run, none twice
    assert len((out / "episodes.jsonl").read_text().splitlines()) == len(got)
    assert {k: got[k] for k in kept} == kept
