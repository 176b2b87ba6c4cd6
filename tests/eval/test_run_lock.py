"""One writer per run folder: a second writer is refused in one line naming the live holder's pid;
the lock of a killed writer is taken over. Every holder here is a real second process."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time

import pytest

from eve_gym.runs import LOCK_NAME, RunDirectory, RunLock, RunLocked, make_record

HOLD = (
    "import sys, time; from eve_gym.runs import RunLock; RunLock(sys.argv[1]).acquire(); "
    "print('held', flush=True); time.sleep(3600)"
)


def _holder(folder) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def _kill(proc: subprocess.Popen) -> None:
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)


def test_a_live_holder_is_named_and_a_killed_ones_lock_is_taken_over(tmp_path, caplog):
    proc = _holder(tmp_path)
    try:
        with pytest.raises(RunLocked, match=rf"is being written by another process \(pid {proc.pid}\b") as exc:
            RunLock(tmp_path).acquire()
        assert exc.value.pid == proc.pid and "\n" not in str(exc.value)
    finally:
        _kill(proc)
    with caplog.at_level(logging.WARNING), RunLock(tmp_path) as lock:  # the kernel dropped the dead one's lock
        assert lock.holder() == os.getpid()
        with RunLock(tmp_path):  # nested in the same process (preflight, then run_eval)
            pass
        assert lock.holder() == os.getpid()
    assert f"took over the lock of pid {proc.pid}, which ended without releasing it" in caplog.text
    assert (tmp_path / LOCK_NAME).read_text() == ""  # a clean release leaves no pid behind


def test_a_refused_config_releases_the_lock_for_the_next_call_in_the_same_process(tmp_path, capsys):
    """eve-eval takes --out's lock before preflight; a ConfigError there exits 2 and releases it, so a second
    in-process call is refused for its config again (not for a stale lock) and another writer can take it."""
    import fcntl

    from eve_gym.cli import eval as cli

    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text("{}")  # results: refused without --resume / --overwrite
    for _ in range(2):
        with pytest.raises(SystemExit) as exc:
            cli.main(["--tasks", "Pendulum-v1", "--arms", "base", "--out", str(out)])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "already holds results" in err[0], err
        assert RunLock._held == {}
        assert (out / LOCK_NAME).read_text() == ""  # a clean release: no pid left behind
    fd = os.open(out / LOCK_NAME, os.O_RDWR)  # a new open file description: conflicts with a lock still held
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        os.close(fd)


def test_merge_into_a_folder_another_process_writes_is_refused(tmp_path, capsys):
    from eve_gym.cli import eval as cli

    src = RunDirectory(tmp_path / "src")
    src.write_manifest({})
    src.append(make_record(arm="base", task="T", episode_id=0, seed=0))
    out = tmp_path / "out"
    out.mkdir()
    proc = _holder(out)
    try:
        with pytest.raises(SystemExit) as exc:
            cli.main(["merge", str(src.out_dir), "--out", str(out)])
    finally:
        _kill(proc)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"pid {proc.pid}" in err[0] and err[0].startswith("eve-eval: error: --out:")
    assert not (out / "episodes.jsonl").exists()


@pytest.mark.slow
def test_a_second_eve_eval_on_a_folder_a_live_run_writes_is_refused(tmp_path, capsys, caplog):
    """A real eve-eval run holds --out; a second eve-eval (plain, --resume, --overwrite) is refused naming its
    pid and deletes nothing; after a kill -9 of the first, --resume takes its lock over and completes."""
    from eve_gym.cli import eval as cli

    args = ["--tasks", "Pendulum-v1", "--arms", "base", "--num-candidates", "4"]
    out = tmp_path / "run"
    writer = subprocess.Popen(
        [sys.executable, "-m", "eve_gym.cli.eval", *args, "--episodes", "2000", "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        episodes = out / "episodes.jsonl"
        deadline = time.monotonic() + 600
        while not (episodes.exists() and episodes.read_text().count("\n") >= 1):
            assert writer.poll() is None, writer.communicate()[1][-2000:]
            assert time.monotonic() < deadline
            time.sleep(0.2)
        for extra in ([], ["--resume"], ["--overwrite"]):
            with pytest.raises(SystemExit) as exc:
                cli.main([*args, "--episodes", "3", "--out", str(out), *extra])
            assert exc.value.code == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and f"is being written by another process (pid {writer.pid}" in err[0], err
        assert writer.poll() is None  # the refusals happened while it was writing
        assert episodes.read_text().count("\n") >= 1  # --overwrite deleted nothing
    finally:
        os.kill(writer.pid, signal.SIGKILL)
        writer.wait(timeout=60)
    with caplog.at_level(logging.WARNING):
        cli.main([*args, "--episodes", "3", "--out", str(out), "--resume"])
    assert f"took over the lock of pid {writer.pid}" in caplog.text
    keys = [(r["arm"], r["task"], r["episode_id"]) for r in RunDirectory(out).read_records()]
    assert len(keys) == len(set(keys)) and {k[2] for k in keys} >= {0, 1, 2}
