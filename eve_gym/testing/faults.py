"""Faults injected into worker processes by construction: a native crash or a hang inside an episode.

Tests hand :class:`FaultyEpisodes` to :func:`eve_gym.eval.evaluate.run_eval` (``episode_fn``) or
:func:`eve_gym.eval.ray_executor.run_on_ray` (``job_fn``); it is pickled to the workers and runs
the real job (``eve_gym.eval.worker._job``), except that on the episodes it names the env's step
(``ChunkExecution.step``) crashes the process with SIGSEGV, or blocks for ever, after
``after_steps`` steps: the process dies in the middle of an episode, as with a PhysX crash, or
hangs, as with a deadlocked renderer. No timing decides which episode fails.

:class:`HangAtStartUp` wraps a job function so that a worker process (or Ray actor) blocks for
ever while it starts: unpickling the job function is the child's first import of the worker's code,
and there it hangs, as with an import or a driver that blocks (the first process only, claimed by
an exclusive file create, or every one).

:func:`toy_job` is the same for plain values (the pool's own tests): ``("segv", x)``,
``("kill", x)``, ``("hang", x)``, ``("raise", x)``, or ``("ok", x)`` which returns ``x``;
:func:`process_facts` reports what the worker process that runs it sees (environment, directory,
modules already imported).

Example:
    >>> toy_job(("ok", 3))
    3
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = ["FaultyEpisodes", "HangAtStartUp", "process_facts", "toy_job"]


def _crash(kind: str) -> None:
    if kind == "segv":
        os.kill(os.getpid(), signal.SIGSEGV)
    elif kind == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    elif kind == "hang":
        threading.Event().wait()  # nothing sets it: blocks until the process is killed
    else:
        raise ValueError(f"unknown fault {kind!r}")


def toy_job(job):
    """``(kind, value)`` -> ``value`` for "ok"; crashes, hangs or raises (RuntimeError) for the others."""
    kind, value = job
    if kind == "ok":
        return value
    if kind == "raise":
        raise RuntimeError(f"raised on {value!r}")
    _crash(kind)
    return value


def process_facts(names: tuple[tuple[str, ...], tuple[str, ...]]) -> dict:
    """``(env_vars, modules)`` -> what this process sees: those variables, its directory, which modules it imported.

    Example:
        >>> facts = process_facts((("EVE_NO_SUCH_VAR",), ("sys",)))
        >>> facts["env"]
        {'EVE_NO_SUCH_VAR': None}
        >>> facts["modules"]
        {'sys': True}
    """
    env_vars, modules = names
    return {
        "pid": os.getpid(),
        "ppid": os.getppid(),
        "env": {n: os.environ.get(n) for n in env_vars},
        "cwd": os.getcwd(),
        "modules": {m: m in sys.modules for m in modules},
    }


@dataclass(frozen=True)
class FaultyEpisodes:
    """The worker's job, with ``segv`` / ``kill`` / ``hang`` episodes (by episode id) failing in their env step.

    Attributes:
        segv, kill, hang: episode ids (any task and arm) whose step ``after_steps`` crashes the worker
            (SIGSEGV, SIGKILL) or blocks for ever.
        after_steps: env steps (replans) of the episode that run first.
    """

    segv: frozenset[int] = field(default_factory=frozenset)
    kill: frozenset[int] = field(default_factory=frozenset)
    hang: frozenset[int] = field(default_factory=frozenset)
    after_steps: int = 2

    def __call__(self, job):
        from eve_gym.eval import worker  # noqa: PLC0415  keeps torch and the eval stack off the toy-job workers' start-up (tests/eval/test_pool.py)
        from eve_gym.wrappers import chunk_execution  # noqa: PLC0415  keeps torch and the eval stack off the toy-job workers' start-up (tests/eval/test_pool.py)

        episode_id = job[2]
        kind = next((k for k in ("segv", "kill", "hang") if episode_id in getattr(self, k)), None)
        if kind is None:
            return worker._job(job)
        cls = chunk_execution.ChunkExecution
        real, steps = cls.step, [0]

        def step(env, action):
            steps[0] += 1
            if steps[0] > self.after_steps:
                _crash(kind)
            return real(env, action)

        cls.step = step
        try:
            return worker._job(job)
        finally:
            cls.step = real


@dataclass(frozen=True)
class HangAtStartUp:
    """A job function whose unpickling, in the process that starts to run it, blocks for ever.

    A pool worker or Ray actor unpickles its job function as it starts (before its first job): the
    first process to do so (it creates ``marker`` exclusively; the parent only pickles) hangs there,
    the ones after it run ``job_fn`` (default ``eve_gym.eval.worker._job``). ``always``: every one hangs.

    Attributes:
        marker: a path that does not exist yet (the first unpickler creates it).
        job_fn: the job function run by the processes that do not hang.
        always: every process that unpickles it hangs.
    """

    marker: str
    job_fn: Callable | None = None
    always: bool = False

    def __setstate__(self, state: dict) -> None:
        for k, v in state.items():
            object.__setattr__(self, k, v)
        try:
            os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            first = True
        except FileExistsError:
            first = False
        if first or self.always:
            _crash("hang")

    def __call__(self, job):
        if self.job_fn is not None:
            return self.job_fn(job)
        from eve_gym.eval import worker  # noqa: PLC0415  keeps torch and the eval stack off the toy-job workers' start-up (tests/eval/test_pool.py)

        return worker._job(job)
