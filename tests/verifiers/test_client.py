"""Tests for eve_gym.verifiers.client.VLMClient against the scripted loopback server."""

from __future__ import annotations

import asyncio
import base64
import logging

import cv2
import httpx
import numpy as np
import pytest

from eve_gym.testing.policy_servers import free_port
from eve_gym.verifiers.client import VLMClient, VLMRequestError, resize_for_vlm

SCHEMA = {
    "type": "object",
    "properties": {"answer": {"type": "string", "enum": ["yes", "no"]}},
    "required": ["answer"],
}
IMAGE = np.zeros((64, 128, 3), np.uint8)
SECRET = "sk-test-SECRET-0123456789"


def chat(client: VLMClient, n: int = 1, schema: dict | None = SCHEMA) -> list:
    """Run `n` concurrent achat calls in one fresh loop; exceptions are returned, not raised."""

    async def main() -> list:
        async with client:
            return await asyncio.gather(
                *(client.achat("Is it red?", [IMAGE], schema) for _ in range(n)), return_exceptions=True
            )

    return asyncio.run(main())


@pytest.mark.vlm
def test_client_sends_openai_chat_request(make_server, monkeypatch) -> None:
    monkeypatch.setenv("EVE_VLM_API_KEY", SECRET)
    server = make_server(replies="valid")
    (result,) = chat(VLMClient([server.base_url], "qwen", image_size=56, temperature=0.0, max_tokens=77))
    assert result.text == '{"answer": "yes"}' and result.endpoint == server.base_url and result.attempts == 1
    (req,) = server.requests
    body = req["json"]
    assert req["path"] == "/v1/chat/completions" and req["headers"]["authorization"] == f"Bearer {SECRET}"
    assert body["model"] == "qwen" and body["max_tokens"] == 77 and body["temperature"] == 0.0
    content = body["messages"][0]["content"]
    assert [c["type"] for c in content] == ["image_url", "text"] and content[1]["text"] == "Is it red?"
    url = content[0]["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    decoded = cv2.imdecode(np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (28, 56, 3)
    assert body["response_format"] == {
        "type": "json_schema",
        "json_schema": {"name": "verifier_reply", "schema": SCHEMA},
    }


@pytest.mark.vlm
def test_client_omits_auth_header_without_key(make_server, monkeypatch) -> None:
    monkeypatch.delenv("EVE_VLM_API_KEY", raising=False)
    server = make_server()
    chat(VLMClient(server.base_url, "m"), schema=None)
    assert "authorization" not in server.requests[0]["headers"]
    assert "response_format" not in server.requests[0]["json"]


@pytest.mark.vlm
@pytest.mark.parametrize("max_retries", [0, 2])
def test_client_retries_5xx_a_bounded_number_of_times(make_server, max_retries) -> None:
    server = make_server(replies="http500")
    (err,) = chat(VLMClient([server.base_url], "m", max_retries=max_retries, backoff_s=0.0))
    assert isinstance(err, VLMRequestError) and err.status == 500 and err.attempts == max_retries + 1
    assert len(server.requests) == max_retries + 1


@pytest.mark.vlm
def test_client_does_not_retry_4xx(make_server) -> None:
    server = make_server(replies="http400")
    (err,) = chat(VLMClient([server.base_url], "m", max_retries=3, backoff_s=0.0))
    assert isinstance(err, VLMRequestError) and err.status == 400 and len(server.requests) == 1


@pytest.mark.vlm
def test_client_times_out_on_a_hanging_server_without_retry(make_server) -> None:
    server = make_server(replies="hang", hang_s=10.0)
    (err,) = chat(VLMClient([server.base_url], "m", timeout_s=0.3, max_retries=2, backoff_s=0.0))
    assert isinstance(err, VLMRequestError) and err.kind == "timeout"
    assert len(server.requests) == 1 and err.attempts == 1  # a timeout is not retried (pytest-timeout guards hangs)


@pytest.mark.vlm
def test_client_retries_refused_connection_then_fails_over(make_server) -> None:
    dead = f"http://127.0.0.1:{free_port()}/v1"
    (err,) = chat(VLMClient([dead], "m", max_retries=2, backoff_s=0.0))
    assert isinstance(err, VLMRequestError) and err.kind == "connection" and err.attempts == 3
    server = make_server()
    (ok,) = chat(VLMClient([dead, server.base_url], "m", max_retries=1, backoff_s=0.0))
    assert ok.endpoint == server.base_url and ok.attempts == 2


@pytest.mark.vlm
def test_client_falls_back_when_response_format_is_rejected(make_server, caplog) -> None:
    server = make_server(replies="response_format_400", payload={"answer": "no"})
    client = VLMClient([server.base_url], "m", max_retries=0)
    with caplog.at_level(logging.WARNING):
        (first,) = chat(client)
    (second,) = chat(client)
    assert first.text == second.text == '{"answer": "no"}' and first.attempts == 2
    assert ["response_format" in r["json"] for r in server.requests] == [True, False, False]
    assert client.use_response_format is False and "response_format" in caplog.text


@pytest.mark.vlm
def test_client_routes_to_least_loaded_endpoint(make_server) -> None:
    slow, fast = make_server(latency_s=0.6), make_server()
    client = VLMClient([slow.base_url, fast.base_url], "m")

    async def main() -> list:
        async with client:
            long = asyncio.create_task(client.achat("long", [], None))
            await asyncio.sleep(0.15)  # the long request now occupies the slow endpoint
            short = [await client.achat("short", [], None) for _ in range(3)]
            return [await long, *short]

    results = asyncio.run(main())
    assert [r.endpoint for r in results] == [slow.base_url] + [fast.base_url] * 3
    assert len(slow.requests) == 1 and len(fast.requests) == 3


@pytest.mark.vlm
def test_client_breaks_routing_ties_round_robin(make_server) -> None:
    a, b = make_server(), make_server()
    client = VLMClient([a.base_url, b.base_url], "m")

    async def main() -> list:
        async with client:
            return [(await client.achat("q", [], None)).endpoint for _ in range(4)]

    assert asyncio.run(main()) == [a.base_url, b.base_url] * 2


@pytest.mark.vlm
def test_client_runs_requests_concurrently(make_server) -> None:
    n, latency = 8, 0.5
    server = make_server(latency_s=latency)
    results = chat(VLMClient([server.base_url], "m", max_concurrency=n), n=n)
    assert all(r.text for r in results)
    assert server.max_in_flight == n  # all n in flight at once (serial requests would give 1); speed: benchmarks/


@pytest.mark.vlm
def test_client_honours_max_concurrency(make_server) -> None:
    server = make_server(latency_s=0.2)
    client = VLMClient([server.base_url], "m", max_concurrency=2)
    results = chat(client, n=6)
    assert len(results) == 6 and all(r.attempts == 1 for r in results)
    assert server.max_in_flight == 2 and client.in_flight == [0]


@pytest.mark.vlm
def test_client_never_logs_the_api_key(make_server, monkeypatch, caplog) -> None:
    monkeypatch.setenv("EVE_VLM_API_KEY", SECRET)
    servers = [
        make_server(replies=r, hang_s=5.0)
        for r in ("valid", "http500", "http400", "response_format_400", "hang")
    ]
    caplog.set_level(logging.DEBUG)  # every logger, httpx and httpcore included
    errors = []
    for server in servers:
        errors += chat(VLMClient([server.base_url], "m", timeout_s=0.3, max_retries=1, backoff_s=0.0))
    errors += chat(VLMClient([f"http://127.0.0.1:{free_port()}/v1"], "m", max_retries=1, backoff_s=0.0))
    assert all(s.requests[0]["headers"]["authorization"] == f"Bearer {SECRET}" for s in servers)
    assert caplog.text and SECRET not in caplog.text
    assert not any(SECRET in str(e) or SECRET in repr(e) for e in errors)
    client = VLMClient([servers[0].base_url], "m")
    assert SECRET not in repr(client) and SECRET not in repr(vars(client))


@pytest.mark.vlm
def test_client_works_across_fresh_event_loops(make_server) -> None:
    server = make_server()
    client = VLMClient([server.base_url], "m")

    async def once() -> str:
        return (await client.achat("q", [], None)).text  # no aclose: the next loop must cope

    assert asyncio.run(once()) == asyncio.run(once())
    assert len(server.requests) == 2


@pytest.mark.vlm
def test_server_lists_its_model(make_server) -> None:
    server = make_server(model="qwen2.5-vl")
    reply = httpx.get(f"{server.base_url}/models").json()
    assert [m["id"] for m in reply["data"]] == ["qwen2.5-vl"]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"image_size": 100}, "image_size"),
        ({"timeout_s": 0}, "timeout_s"),
        ({"max_retries": -1}, "max_retries"),
        ({"max_concurrency": 0}, "max_concurrency"),
        ({"image_format": "gif"}, "image_format"),
    ],
)
def test_client_rejects_bad_arguments(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        VLMClient(["http://127.0.0.1:1/v1"], "m", **kwargs)


@pytest.mark.parametrize(
    ("shape", "size", "expected"),
    [((512, 512), 448, (448, 448)), ((480, 640), 448, (336, 448)), ((20, 20), 56, (56, 56))],
)
def test_resize_for_vlm_gives_multiples_of_28(shape, size, expected) -> None:
    assert resize_for_vlm(np.zeros((*shape, 3), np.uint8), size).shape[:2] == expected


def test_resize_for_vlm_rejects_float_images() -> None:
    with pytest.raises(ValueError, match="uint8"):
        resize_for_vlm(np.zeros((8, 8, 3), np.float32), 56)
