"""EpisodePool with real worker processes: a SIGSEGV, a SIGKILL or a hang costs one job, never the run."""

from __future__ import annotations

import pytest

from eve_gym.eval.pool import EpisodePool
from eve_gym.testing.faults import toy_job


def _lost(job, reason):
    return ("lost", job[1], reason)


def test_a_worker_that_dies_or_hangs_costs_its_job_and_is_replaced():
    jobs = [("ok", 0), ("segv", 1), ("ok", 2), ("kill", 3), ("ok", 4), ("hang", 5), ("ok", 6), ("ok", 7)]
    # the limit only ends the hang (which never ends by construction); the other jobs take milliseconds
    with EpisodePool(2, target=toy_job, on_lost=_lost, timeout_s=10.0) as pool:
        out = list(pool.run(jobs))
        stats = dict(pool.stats)
    assert sorted(r for r in out if not isinstance(r, tuple)) == [0, 2, 4, 6, 7]  # every other job ran
    lost = {r[1]: r[2] for r in out if isinstance(r, tuple)}
    assert sorted(lost) == [1, 3, 5] and len(out) == len(jobs)
    assert "killed by SIGSEGV during the episode" in lost[1]
    assert "killed by SIGKILL during the episode" in lost[3]
    assert "ran past the 10 s limit (--episode-timeout-s)" in lost[5]
    assert stats["lost"] == 3 and stats["timeouts"] == 1
    # the workers lost to jobs 1 and 3 were replaced (jobs were left); the hang was the last job running
    assert stats["started"] >= 2 + 2


def test_an_exception_of_the_job_function_is_raised_in_the_caller():
    with EpisodePool(1, target=toy_job, on_lost=_lost) as pool, pytest.raises(RuntimeError, match="raised on 'x'"):
        list(pool.run([("ok", 1), ("raise", "x"), ("ok", 2)]))
    assert pool.pids() == []  # closed: no worker left behind


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="`n` must be >= 1"):
        EpisodePool(0, target=toy_job, on_lost=_lost)
    with pytest.raises(ValueError, match="`timeout_s` must be > 0"):
        EpisodePool(1, target=toy_job, on_lost=_lost, timeout_s=0)
