"""A pool of worker processes that survives its workers: a dead or overrunning one is replaced.

``multiprocessing.Pool`` and ``concurrent.futures.ProcessPoolExecutor`` cannot lose a worker: a
process killed by a native crash (a SIGSEGV in PhysX or SAPIEN) or by the OOM killer leaves the
first hanging on its result for ever and breaks the second whole (``BrokenProcessPool``), with
every job in flight lost. :class:`EpisodePool` gives each worker a pipe of its own and watches
its process: a worker that dies during a job, or runs one past ``timeout_s`` (then it is killed),
turns that one job into ``on_lost(job, reason)`` (an error record for ``eve-eval``), a fresh
worker takes its place, and the other jobs go on. A worker that hangs at start-up (its imports or
its initializer block, so it never takes its first job) is killed after ``startup_timeout_s``
(default ``timeout_s``) and replaced, its job given to the new worker (no episode is lost); after
``max_startup_failures`` such workers in a row the pool raises :class:`WorkersCannotStart` (one
line: ``eve-eval`` stops, exit 1, the records so far kept). Exceptions the job function raises in a worker
are raised again in the caller (``eve-eval``'s full-disk stop), after every worker is stopped.

Workers start from a fork server (``multiprocessing``'s ``"forkserver"`` start method, where the platform has
it; ``"spawn"`` elsewhere): one clean process that imported the modules in ``preload`` once and forks each
worker from that state, so that a worker, a replacement included, starts without importing torch and
ManiSkill again (~5 s of CPU each). The fork server is the process's, started by its first pool; it forks
from a single thread, never from the caller (whose threads may hold locks). Each worker still gets the
caller's environment variables, working directory and ``sys.path`` of the moment it starts, as a spawned one
would; only what the preloaded modules read at import time (``OMP_NUM_THREADS``, ``MS_ASSET_DIR``, ...) stays
as it was when the fork server started.

Example:
    >>> with EpisodePool(2, target=abs, on_lost=lambda job, why: why) as pool:
    ...     sorted(pool.run([-1, -2, 3]))
    [1, 2, 3]

Change logs:
    0.1.0: first version.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from multiprocessing.connection import wait
from typing import Any

__all__ = [
    "EpisodePool",
    "WorkersCannotStart",
    "default_start_method",
    "describe_exit",
    "episode_started",
    "preload_fork_server",
]

logger = logging.getLogger(__name__)


def describe_exit(exitcode: int | None) -> str:
    """``"killed by SIGSEGV"`` for a negative exit code, ``"exited with status 3"`` otherwise.

    Example:
        >>> describe_exit(-11), describe_exit(1)
        ('killed by SIGSEGV', 'exited with status 1')
    """
    if exitcode is not None and exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exited with status {exitcode}"


def default_start_method() -> str:
    """``"forkserver"`` where this platform has it (Linux, macOS), else ``"spawn"``."""
    return "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"


def preload_fork_server(modules: Sequence[str]) -> None:
    """The modules this process's fork server imports when it starts (no effect on one already running).

    ``"__main__"`` comes first, as in ``multiprocessing``'s own default, for a job function defined in the caller's
    script.
    """
    mp.set_forkserver_preload(["__main__", *modules])


class WorkersCannotStart(RuntimeError):
    """Worker processes kept hanging at start-up (before their first job) past the pool's limit."""


_CONN = None  # in a worker process: its pipe to the pool


def episode_started() -> None:
    """Called by a job in a pool worker: its time limit starts again from now (no-op outside a pool).

    ``eve-eval``'s job calls it once the (task, arm) runtime is built, so a first episode's env build and
    the episode itself each get the whole ``timeout_s``.
    """
    if _CONN is not None:
        _CONN.send(("started", None))


def _serve(
    conn,
    environ: dict[str, str],
    target: Callable,
    initializer: Callable | None,
    initargs: tuple,
    finalizer: Callable | None,
) -> None:
    """A worker's loop: ``("started", None)`` when it takes a job, then ``("ok", result)`` or ``("raise", exc)``.

    ``environ`` is the caller's environment when the worker was started (a forked worker would otherwise have
    the fork server's, as it was when that started).
    """
    global _CONN
    _CONN = conn
    if dict(os.environ) != environ:
        os.environ.clear()
        os.environ.update(environ)
    if initializer is not None:
        initializer(*initargs)
    try:
        while True:
            job = conn.recv()
            if job is None:
                return
            conn.send(("started", None))
            try:
                out = ("ok", target(job))
            except Exception as e:  # noqa: BLE001 - raised again in the caller
                out = ("raise", e)
            try:
                conn.send(out)
            except Exception as e:  # noqa: BLE001 - an exception that does not pickle
                conn.send(("raise", RuntimeError(f"{type(out[1]).__name__}: {out[1]}")))
                logger.debug("unpicklable result: %s", e)
    except (EOFError, KeyboardInterrupt):  # the caller went away
        return
    finally:
        if finalizer is not None:
            finalizer()


class _Worker:
    def __init__(self, ctx, args: tuple, name: str) -> None:
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_serve, args=(child, dict(os.environ), *args), name=name, daemon=True)
        self.proc.start()
        child.close()
        self.job: Any = None
        self.busy = False
        self.since: float | None = None  # when the worker reported taking its job
        self.sent: float | None = None  # when its job was sent (the start-up clock until it takes it)
        self.key: int | None = None  # the job's index in the run

    def stop(self, *, kill: bool = False, grace_s: float = 30.0) -> None:
        if kill:
            self.proc.kill()
        else:
            try:
                self.conn.send(None)
            except OSError:
                pass
            self.proc.join(grace_s)
            if self.proc.is_alive():
                self.proc.kill()
        self.proc.join()
        self.conn.close()


class EpisodePool:
    """``n`` worker processes running ``target(job)``; a lost worker costs one job, not the run.

    Args:
        n: worker processes (>= 1).
        target: the job function, importable by name (it is pickled by reference to the workers).
        on_lost: ``on_lost(job, reason) -> result`` for a job whose worker died or overran ``timeout_s``.
        initializer, initargs: run once in each worker before its first job (a replacement too).
        finalizer: run in a worker when it is stopped cleanly (closing its envs).
        timeout_s: the most seconds a job may run, counted from when its worker takes it, and again from
            each :func:`episode_started` the job calls; None: no limit.
        startup_timeout_s: the most seconds a worker may take to start (spawn, imports, ``initializer``)
            and take the job it was sent; default ``timeout_s``.
        max_startup_failures: workers in a row that do not start within ``startup_timeout_s`` before the pool
            raises :class:`WorkersCannotStart`; each one's job goes to the next worker.
        context: the ``multiprocessing`` start method; None: :func:`default_start_method`.
        preload: modules the fork server imports once, before it forks the first worker (``"forkserver"``
            only; a no-op once this process's fork server runs, which keeps what it imported). A module that
            fails to import there is imported by each worker as it needs it.

    ``pids()`` lists the live workers' pids; ``stats`` counts ``started`` workers, ``lost`` jobs,
    ``timeouts`` among them, and ``startup_timeouts`` (workers killed before they took a job).
    """

    def __init__(
        self,
        n: int,
        *,
        target: Callable,
        on_lost: Callable[[Any, str], Any],
        initializer: Callable | None = None,
        initargs: tuple = (),
        finalizer: Callable | None = None,
        timeout_s: float | None = None,
        startup_timeout_s: float | None = None,
        max_startup_failures: int = 3,
        context: str | None = None,
        preload: Sequence[str] = (),
    ) -> None:
        if n < 1:
            raise ValueError(f"`n` must be >= 1, got {n}")
        if timeout_s is not None and not timeout_s > 0:
            raise ValueError(f"`timeout_s` must be > 0 or None, got {timeout_s}")
        if startup_timeout_s is not None and not startup_timeout_s > 0:
            raise ValueError(f"`startup_timeout_s` must be > 0 or None, got {startup_timeout_s}")
        self.startup_timeout_s = startup_timeout_s if startup_timeout_s is not None else timeout_s
        if max_startup_failures < 1:
            raise ValueError(f"`max_startup_failures` must be >= 1, got {max_startup_failures}")
        self.max_startup_failures = max_startup_failures
        self._startup_streak = 0  # workers in a row killed at start-up
        self.n, self.on_lost, self.timeout_s = n, on_lost, timeout_s
        self._ctx = mp.get_context(context or default_start_method())
        if self._ctx.get_start_method() == "forkserver" and preload:
            preload_fork_server(preload)
        self._args = (target, initializer, initargs, finalizer)
        self._workers: list[_Worker] = []
        self.stats = {"started": 0, "lost": 0, "timeouts": 0, "startup_timeouts": 0}

    def _spawn(self) -> _Worker:
        self.stats["started"] += 1
        return _Worker(self._ctx, self._args, name=f"eve-worker-{self.stats['started']}")

    def pids(self) -> list[int]:
        return [w.proc.pid for w in self._workers if w.proc.is_alive()]

    def run(self, jobs: Sequence) -> Iterator:
        """Yields one result per job (``target``'s, or ``on_lost``'s), in the order they finish."""
        pending = list(reversed(list(enumerate(jobs))))  # (index, job); pop() from the end keeps the order
        while pending or any(w.busy for w in self._workers):
            while pending and (len(self._workers) < self.n or any(not w.busy for w in self._workers)):
                w = next((w for w in self._workers if not w.busy), None)
                if w is None:
                    w = self._spawn()
                    self._workers.append(w)
                try:
                    w.conn.send(pending[-1][1])
                except OSError:  # it died while idle (killed between jobs): a new one takes the job
                    logger.warning(
                        "idle worker pid %d %s; starting a new worker", w.proc.pid, describe_exit(w.proc.exitcode)
                    )
                    w.stop(kill=True)
                    self._workers.remove(w)
                    continue
                (w.key, w.job), w.busy, w.since, w.sent = pending.pop(), True, None, time.monotonic()
            busy = [w for w in self._workers if w.busy]
            ready = set(wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=self._wait_s(busy)))
            for w in busy:
                out = self._collect(w, ready)
                if out is not None:
                    yield out[0]
                elif self._startup_overdue(w):
                    pending.append(self._restart(w))  # next in line, on a new worker

    def _wait_s(self, busy: list[_Worker]) -> float | None:
        now = time.monotonic()
        left = [self.timeout_s - (now - w.since) for w in busy if w.since is not None and self.timeout_s is not None]
        left += [
            self.startup_timeout_s - (now - w.sent)
            for w in busy
            if w.since is None and w.sent is not None and self.startup_timeout_s is not None
        ]
        return max(0.0, min(left)) + 0.01 if left else None

    def _collect(self, w: _Worker, ready: set) -> tuple[Any] | None:
        """The result of ``w``'s job as a 1-tuple when it is done (or lost), else None."""
        if w.conn in ready or w.conn.poll():
            try:
                kind, value = w.conn.recv()
            except (EOFError, OSError):  # its end of the pipe closed: the process is ending
                kind, value = "dead", None
                w.proc.join(10.0)
            if kind == "started":
                w.since = time.monotonic()
                self._startup_streak = 0
                return None
            if kind == "ok":
                w.busy, w.job = False, None
                return (value,)
            if kind == "raise":
                raise value
        if not w.proc.is_alive():
            w.proc.join()
            return (self._replace(w, f"worker process {describe_exit(w.proc.exitcode)} during the episode"),)
        if self.timeout_s is not None and w.since is not None and time.monotonic() - w.since > self.timeout_s:
            self.stats["timeouts"] += 1
            return (
                self._replace(
                    w,
                    f"episode ran past the {self.timeout_s:g} s limit (--episode-timeout-s); its worker was killed",
                    kill=True,
                ),
            )
        return None

    def _startup_overdue(self, w: _Worker) -> bool:
        """``w`` was sent a job more than ``startup_timeout_s`` ago and has not taken it: it hangs at start-up."""
        return (
            self.startup_timeout_s is not None
            and w in self._workers
            and w.busy
            and w.since is None
            and w.sent is not None
            and time.monotonic() - w.sent > self.startup_timeout_s
        )

    def _restart(self, w: _Worker) -> tuple[int, Any]:
        """Kills ``w`` (hung before its first job) and gives back its (index, job) for the next worker.

        Raises:
            WorkersCannotStart: ``max_startup_failures`` workers in a row hung at start-up.
        """
        self.stats["startup_timeouts"] += 1
        self._startup_streak += 1
        logger.warning(
            "worker pid %d did not start within the %g s limit (--startup-timeout-s, default "
            "--episode-timeout-s): its imports or initializer hang; killed, its job %s goes to a new worker",
            w.proc.pid,
            self.startup_timeout_s,
            w.job,
        )
        w.stop(kill=True)
        self._workers.remove(w)
        if self._startup_streak >= self.max_startup_failures:
            raise WorkersCannotStart(
                f"{self._startup_streak} worker processes in a row did not start within the "
                f"{self.startup_timeout_s:g} s limit (--startup-timeout-s, default --episode-timeout-s): their "
                "imports or initializer hang (a stuck import, GPU or renderer driver?); the records so far are "
                "kept, rerun with --resume once workers start"
            )
        return w.key, w.job

    def _replace(self, w: _Worker, reason: str, *, kill: bool = False) -> Any:
        job = w.job
        self.stats["lost"] += 1
        logger.warning("%s (pid %d, job %s); starting a new worker", reason, w.proc.pid, job)
        if kill:
            w.stop(kill=True)
        else:
            w.proc.join()
            w.conn.close()
        self._workers.remove(w)
        return self.on_lost(job, reason)

    def close(self) -> None:
        """Stops every worker (cleanly, its ``finalizer`` run; a busy one is killed)."""
        for w in self._workers:
            w.stop(kill=w.busy)
        self._workers.clear()

    def __enter__(self) -> EpisodePool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
