"""Tests for eve_gym.testing.vlm_server.ScriptedVLMServer itself."""

from __future__ import annotations

import httpx
import pytest

from eve_gym.testing import Reply, ScriptedVLMServer, payload_from_schema


def post(server: ScriptedVLMServer, body: dict, **kw) -> httpx.Response:
    return httpx.post(f"{server.base_url}/chat/completions", json=body, timeout=5, **kw)


def content(resp: httpx.Response) -> str:
    return resp.json()["choices"][0]["message"]["content"]


@pytest.mark.vlm
def test_server_script_repeats_last_entry_or_cycles(make_server) -> None:
    server = make_server(replies=["http500", "valid"], payload={"a": 1})
    assert [post(server, {}).status_code for _ in range(3)] == [500, 200, 200]
    cycling = make_server(replies=["http500", "valid"], cycle=True)
    assert [post(cycling, {}).status_code for _ in range(3)] == [500, 200, 500]
    assert [r["behaviour"] for r in server.requests] == ["http500", "valid", "valid"]


@pytest.mark.vlm
def test_server_callable_hook_and_api_key(make_server) -> None:
    server = make_server(replies=lambda req: f"model={req['model']}", api_key="k")
    assert post(server, {"model": "x"}).status_code == 401
    assert content(post(server, {"model": "x"}, headers={"Authorization": "Bearer k"})) == "model=x"


@pytest.mark.vlm
def test_server_derives_payload_from_schema(make_server) -> None:
    schema = {
        "type": "object",
        "properties": {"reasoning": {"type": "string"}, "pick": {"enum": ["none", "red"]}},
    }
    server = make_server(replies=[Reply("valid"), Reply("invalid_choice")])
    body = {"response_format": {"type": "json_schema", "json_schema": {"name": "x", "schema": schema}}}
    assert content(post(server, body)) == '{"reasoning": "scripted reply", "pick": "red"}'
    assert (
        content(post(server, {})) == '{"reasoning": "scripted reply", "pick": "ultraviolet"}'
    )  # last schema reused


def test_payload_from_schema_nested() -> None:
    schema = {
        "type": "object",
        "properties": {
            "action": {
                "type": "object",
                "properties": {"move": {"enum": [-1, 0]}, "n": {"type": ["null", "integer"]}},
            }
        },
    }
    assert payload_from_schema(schema) == {"action": {"move": -1, "n": 0}}


def test_server_rejects_unknown_behaviours() -> None:
    with pytest.raises(ValueError, match="unknown behaviour"):
        ScriptedVLMServer(replies=["teleport"])
    with pytest.raises(ValueError, match="`behaviour`"):
        Reply("teleport")
    with pytest.raises(RuntimeError, match="not running"):
        _ = ScriptedVLMServer().base_url
