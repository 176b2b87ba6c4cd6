"""EpisodePool with real worker processes: a SIGSEGV, a SIGKILL or a hang costs one job, never the run."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from eve_gym.eval.pool import EpisodePool, WorkersCannotStart
from eve_gym.testing.faults import HangAtStartUp, toy_job

# a healthy worker's start-up (spawn, import eve_gym) takes seconds: the limits are there for the hangs only
STARTUP_S = 120.0


def _lost(job, reason):
    return ("lost", job[1], reason)


def test_a_worker_that_dies_or_hangs_costs_its_job_and_is_replaced():
    jobs = [("ok", 0), ("segv", 1), ("ok", 2), ("kill", 3), ("ok", 4), ("hang", 5), ("ok", 6), ("ok", 7)]
    # the limit only ends the hang (which never ends by construction); the other jobs take milliseconds
    with EpisodePool(2, target=toy_job, on_lost=_lost, timeout_s=5.0, startup_timeout_s=STARTUP_S) as pool:
        out = list(pool.run(jobs))
        stats = dict(pool.stats)
    assert sorted(r for r in out if not isinstance(r, tuple)) == [0, 2, 4, 6, 7]  # every other job ran
    lost = {r[1]: r[2] for r in out if isinstance(r, tuple)}
    assert sorted(lost) == [1, 3, 5] and len(out) == len(jobs)
    assert "killed by SIGSEGV during the episode" in lost[1]
    assert "killed by SIGKILL during the episode" in lost[3]
    assert "ran past the 5 s limit (--episode-timeout-s)" in lost[5]
    assert stats["lost"] == 3 and stats["timeouts"] == 1
    # the workers lost to jobs 1 and 3 were replaced (jobs were left); the hang was the last job running
    assert stats["started"] >= 2 + 2


@pytest.mark.slow
def test_a_worker_that_hangs_at_start_up_is_replaced_and_the_run_goes_on(tmp_path):
    # the first worker hangs for ever while it unpickles its job function (its first import of the worker
    # code): it is killed at the limit and a new worker takes its job and the others. The limit must exceed a
    # healthy worker's start-up: a fork of the fork server (started first, by a pool of its own: its start-up
    # imports the stack once, whichever test comes first) that imports eve_gym.testing.faults, no torch (under a
    # second here; 10 s leaves a loaded machine a wide margin)
    with EpisodePool(1, target=toy_job, on_lost=_lost, startup_timeout_s=STARTUP_S) as warm:  # the server is up
        assert list(warm.run([("ok", -1)])) == [-1]
    target = HangAtStartUp(str(tmp_path / "hung"), job_fn=toy_job)
    jobs = [("ok", i) for i in range(4)]
    with EpisodePool(1, target=target, on_lost=_lost, timeout_s=10.0) as pool:
        out = list(pool.run(jobs))
        stats = dict(pool.stats)
    assert out == [0, 1, 2, 3]  # no job lost, none twice, in order
    assert stats == {"started": 2, "lost": 0, "timeouts": 0, "startup_timeouts": 1}


def test_workers_that_never_start_stop_the_run_in_one_line(tmp_path):
    # every worker hangs at start-up: no healthy process needs to start in time, so the limit can be short
    target = HangAtStartUp(str(tmp_path / "hung"), job_fn=toy_job, always=True)
    pool = EpisodePool(2, target=target, on_lost=_lost, timeout_s=2.0, max_startup_failures=3)
    with pool, pytest.raises(WorkersCannotStart) as exc:
        list(pool.run([("ok", i) for i in range(4)]))
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("3 worker processes in a row did not start within the 2 s limit")
    assert "--episode-timeout-s" in msg and "--resume" in msg
    assert pool.stats["startup_timeouts"] == 3 and pool.stats["lost"] == 0 and pool.pids() == []


def test_an_exception_of_the_job_function_is_raised_in_the_caller():
    with EpisodePool(1, target=toy_job, on_lost=_lost) as pool, pytest.raises(RuntimeError, match="raised on 'x'"):
        list(pool.run([("ok", 1), ("raise", "x"), ("ok", 2)]))
    assert pool.pids() == []  # closed: no worker left behind


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="`n` must be >= 1"):
        EpisodePool(0, target=toy_job, on_lost=_lost)
    with pytest.raises(ValueError, match="`timeout_s` must be > 0"):
        EpisodePool(1, target=toy_job, on_lost=_lost, timeout_s=0)
    with pytest.raises(ValueError, match="`startup_timeout_s` must be > 0"):
        EpisodePool(1, target=toy_job, on_lost=_lost, startup_timeout_s=-1)
    with pytest.raises(ValueError, match="`max_startup_failures` must be >= 1"):
        EpisodePool(1, target=toy_job, on_lost=_lost, max_startup_failures=0)


def test_workers_fork_from_a_server_that_imported_the_preload_and_see_the_callers_environment(tmp_path):
    # a fresh interpreter that never imports torch: its workers have torch only if the fork server preloaded it.
    # The second pool finds the fork server running (its preload is fixed); its worker still sees the
    # environment variable and the directory the caller has when that worker starts, as a spawned one would
    code = textwrap.dedent(f"""
        import json, os, sys
        from eve_gym.eval.pool import EpisodePool, default_start_method
        from eve_gym.testing.faults import process_facts
        assert default_start_method() == "forkserver" and "torch" not in sys.modules
        ask = (("EVE_POOL_PROBE",), ("torch", "eve_gym.eval.worker"))
        out = []
        os.environ["EVE_POOL_PROBE"] = "first"
        with EpisodePool(2, target=process_facts, on_lost=print, preload=["eve_gym.eval.worker"]) as pool:
            out += list(pool.run([ask, ask]))
        os.environ["EVE_POOL_PROBE"] = "second"
        os.chdir({str(tmp_path)!r})
        with EpisodePool(1, target=process_facts, on_lost=print) as pool:
            out += list(pool.run([ask]))
        assert "torch" not in sys.modules
        print(json.dumps({{"caller": os.getpid(), "out": out}}))
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    first, second = seen["out"][:2], seen["out"][2]
    for facts in seen["out"]:
        assert facts["modules"] == {"torch": True, "eve_gym.eval.worker": True}  # imported once, by the server
        assert facts["ppid"] != seen["caller"]  # forked by the server, not by the caller
    assert len({f["ppid"] for f in seen["out"]}) == 1  # one fork server for the process's pools
    assert [f["env"]["EVE_POOL_PROBE"] for f in first] == ["first", "first"]
    assert second["env"]["EVE_POOL_PROBE"] == "second" and second["cwd"] == str(tmp_path)
