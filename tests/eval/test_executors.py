"""InFlightEnvs / ComputeLock: many envs' verifier calls in flight at once, their compute never overlapping."""
from __future__ import annotations

import asyncio
import threading

import pytest

from eve_gym.eval.executors import ComputeLock, InFlightEnvs, ReleasingClient, release_while_waiting
from eve_gym.verifiers.client import VLMClient


class _Stack:
    """Stands in for a steered stack: each step computes, then waits on one VLM call (like VerifierEnsemble)."""

    def __init__(self, client, probe: dict) -> None:
        self.client, self.probe = client, probe

    def _compute(self) -> None:
        with self.probe["lock"]:
            self.probe["now"] += 1
            self.probe["max"] = max(self.probe["max"], self.probe["now"])
        threading.Event().wait(0.01)
        with self.probe["lock"]:
            self.probe["now"] -= 1

    def reset(self, *, seed=None):
        self._compute()
        return None, {}

    def step(self, action):
        self._compute()

        async def ask():
            try:
                return await self.client.achat("q", [], None)
            finally:
                await self.client.aclose()

        asyncio.run(ask())
        self._compute()
        return None, 0.0, False, False, {}


def _probe() -> dict:
    return {"lock": threading.Lock(), "now": 0, "max": 0}


@pytest.mark.vlm
def test_waits_overlap_and_compute_does_not(make_server) -> None:
    server = make_server(latency_s=0.3)
    lock, probe = ComputeLock(), _probe()

    class V:  # a verifier with a client, as release_while_waiting expects
        def __init__(self):
            self.client = VLMClient([server.base_url], "m")

    verifiers = [V() for _ in range(4)]
    release_while_waiting(verifiers, lock)
    assert all(isinstance(v.client, ReleasingClient) for v in verifiers)
    pool = InFlightEnvs([_Stack(v.client, probe) for v in verifiers], lock, lambda info: None)
    out = pool.run(1.5)
    assert out["errors"] == [] and min(out["replans"]) >= 1
    assert server.max_in_flight == 4  # every env's call in flight at once (without the release: 1)
    assert probe["max"] == 1  # never two envs computing at once
    assert lock.busy_s > 0


def test_waiting_outside_the_lock_gives_nothing_up() -> None:
    lock = ComputeLock()

    async def value():
        return 3

    assert asyncio.run(lock.waiting(value())) == 3  # not held: no release, no error
    with pytest.raises(RuntimeError, match="does not hold"):
        lock.release()
    with pytest.raises(ValueError, match="slots"):
        ComputeLock(0)
