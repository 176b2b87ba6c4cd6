"""Many steered envs in one process with their verifier calls in flight together (``InFlightEnvs``).

With one env per process, the verifier calls in flight are bounded by the processes a machine can
hold (each ManiSkill env with its policy is ~1 GB of resident memory on its own, ~0.1 GB more per
extra env in the same process). ``InFlightEnvs`` steps N steered stacks in N threads of one
process. A ``ComputeLock`` lets one thread (``slots`` threads) compute at a time: sampling,
the monitor, rendering, decoding, env physics; a thread gives the lock up only while its
verifiers wait for the VLM (``ReleasingClient`` wraps each verifier's client), so while one env
waits for its answers the others step, and up to N x J requests are in flight against the
servers. Each thread's replan still gathers its J verifiers' calls in one event loop
(``VerifierEnsemble``); SAPIEN and torch calls never run concurrently with ``slots=1``.

Example:
    >>> import asyncio
    >>> lock = ComputeLock()
    >>> class Echo:
    ...     async def achat(self, prompt, images, json_schema=None):
    ...         return prompt
    >>> with lock:
    ...     asyncio.run(ReleasingClient(Echo(), lock).achat("hi", []))
    'hi'
    >>> lock.busy_s >= 0.0
    True

Change logs:
    0.1.0: first version.
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

__all__ = ["ComputeLock", "InFlightEnvs", "ReleasingClient", "release_while_waiting"]


class ComputeLock:
    """A semaphore of ``slots`` held by env threads while they compute, released while they wait.

    ``busy_s`` sums the seconds some thread held a slot (with one slot: the time the process
    computed), so ``busy_s / wall`` says whether the CPU or the servers set the pace.
    """

    def __init__(self, slots: int = 1) -> None:
        if slots < 1:
            raise ValueError(f"`slots` must be >= 1, got {slots}")
        self.slots = slots
        self._sem = threading.Semaphore(slots)
        self._local = threading.local()
        self._stat = threading.Lock()
        self.busy_s = 0.0

    def acquire(self) -> None:
        self._sem.acquire()
        self._local.since = time.perf_counter()

    def release(self) -> None:
        since = getattr(self._local, "since", None)
        if since is None:
            raise RuntimeError("ComputeLock.release() by a thread that does not hold it")
        with self._stat:
            self.busy_s += time.perf_counter() - since
        self._local.since = None
        self._sem.release()

    def held(self) -> bool:
        """Whether the calling thread holds a slot."""
        return getattr(self._local, "since", None) is not None

    def __enter__(self) -> ComputeLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    async def waiting(self, awaitable):
        """Awaits ``awaitable`` with this thread's slot given up; the thread's first concurrent wait
        releases it, its last one takes it back (the verifiers of one replan wait together)."""
        depth = getattr(self._local, "waits", 0)
        if depth == 0 and not self.held():  # called outside the lock: nothing to give up
            return await awaitable
        if depth == 0:
            self.release()
        self._local.waits = depth + 1
        try:
            return await awaitable
        finally:
            self._local.waits -= 1
            if self._local.waits == 0:
                self.acquire()


class ReleasingClient:
    """Wraps a VLM client (anything with ``achat``) so that a thread waiting on it gives up the lock."""

    def __init__(self, client: Any, lock: ComputeLock) -> None:
        self.client, self.lock = client, lock

    async def achat(self, prompt: str, images: list, json_schema: dict | None = None):
        return await self.lock.waiting(self.client.achat(prompt, images, json_schema))

    async def aclose(self) -> None:
        close = getattr(self.client, "aclose", None)
        if close is not None:
            await close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.client, name)


def release_while_waiting(verifiers: Sequence, lock: ComputeLock) -> None:
    """Wraps, in place, the ``client`` of every verifier that has one (VLM verifiers)."""
    for v in verifiers:
        if getattr(v, "client", None) is not None and not isinstance(v.client, ReleasingClient):
            v.client = ReleasingClient(v.client, lock)


class InFlightEnvs:
    """Steps N steered stacks in N threads, one computing at a time, their verifier waits overlapping.

    Args:
        stacks: steered envs (``eve_gym.make_steered``), one per thread, built with their verifiers
            passed through :func:`release_while_waiting` with the same ``lock``.
        lock: the :class:`ComputeLock` those clients release.
        policy_step: ``policy_step(info) -> chunk`` (e.g. :func:`eve_gym.nominal_chunk`).

    ``start(seed)`` starts the threads (episodes restart with seeds ``seed + 1000 * i + n`` for
    thread i); ``replans`` counts each thread's finished replans live; ``stop()`` ends every thread
    after its current replan and returns the counts, with ``errors`` listing any exception that
    stopped a thread (the others go on). ``run(seconds)`` is start, wait, stop.
    """

    def __init__(self, stacks: Sequence, lock: ComputeLock, policy_step: Callable) -> None:
        if not stacks:
            raise ValueError("`stacks` must hold at least one env")
        self.stacks, self.lock, self.policy_step = list(stacks), lock, policy_step
        self.replans = [0] * len(self.stacks)
        self.episodes = [0] * len(self.stacks)
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def _loop(self, i: int, env, seed: int) -> None:
        try:
            with self.lock:
                _, info = env.reset(seed=seed + 1000 * i)
            while not self._stop.is_set():
                with self.lock:
                    _, _, term, trunc, info = env.step(self.policy_step(info))
                    self.replans[i] += 1
                    if bool(torch.as_tensor(term).any() or torch.as_tensor(trunc).any()):
                        self.episodes[i] += 1
                        _, info = env.reset(seed=seed + 1000 * i + self.episodes[i])
        except Exception as e:  # noqa: BLE001 - reported to the caller, the other threads go on
            self.errors.append(f"env {i}: {type(e).__name__}: {e}")

    def start(self, *, seed: int = 0) -> None:
        if self._threads:
            raise RuntimeError("InFlightEnvs already started")
        self._stop.clear()
        self._threads = [threading.Thread(target=self._loop, args=(i, env, seed), daemon=True,
                                          name=f"InFlightEnvs-{i}") for i, env in enumerate(self.stacks)]
        for t in self._threads:
            t.start()

    def stop(self) -> dict[str, Any]:
        self._stop.set()
        for t in self._threads:
            t.join()
        self._threads = []
        return {"replans": list(self.replans), "episodes": list(self.episodes), "errors": list(self.errors)}

    def run(self, seconds: float, *, seed: int = 0) -> dict[str, Any]:
        self.start(seed=seed)
        time.sleep(seconds)
        return self.stop()
