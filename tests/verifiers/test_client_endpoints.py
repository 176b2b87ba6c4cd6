"""VLMClient's concurrency cap is per endpoint: each server added adds its room (benchmarks/bench_verifiers.py)."""
from __future__ import annotations

import asyncio

import numpy as np
import pytest

from eve_gym.verifiers.client import VLMClient


@pytest.mark.vlm
def test_max_concurrency_is_per_endpoint(make_server) -> None:
    a, b = make_server(latency_s=0.3), make_server(latency_s=0.3)
    client = VLMClient([a.base_url, b.base_url], "m", max_concurrency=2, image_size=56)
    img = np.zeros((56, 56, 3), np.uint8)

    async def main() -> list:
        async with client:
            return await asyncio.gather(*[client.achat("q", [img], None) for _ in range(8)])

    results = asyncio.run(main())
    assert len(results) == 8 and client.total_concurrency == 4
    # both servers full at once (one cap over both endpoints would leave each at 1), neither above its 2
    assert a.max_in_flight == 2 and b.max_in_flight == 2
    assert client.in_flight == [0, 0]
