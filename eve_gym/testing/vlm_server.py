"""A real OpenAI-compatible HTTP server on loopback whose replies are scripted, for tests and offline demos.

`ScriptedVLMServer` runs `http.server.ThreadingHTTPServer` on 127.0.0.1 (a free port) in a
background thread. It answers `POST /v1/chat/completions` with the next scripted behaviour and
`GET /v1/models` with one model. Request i gets `replies[i]`; once the script runs out the last
entry repeats (or the script starts over with `cycle=True`).

Behaviours (strings), or a `Reply`, or a callable `(request_json) -> str` giving the content:
    "valid": the payload as bare JSON.
    "fenced": the payload inside a ```json fence, with a sentence before it.
    "prose": the payload with prose before and after it.
    "trailing_comma": the payload with a trailing comma (repairable).
    "malformed": text with no JSON object in it (unrepairable).
    "invalid_choice": the payload with every value but "reasoning" replaced by "ultraviolet".
    "http500" / "http400": that status, OpenAI-style error body.
    "hang": waits `hang_s` (longer than any client timeout) before answering "valid".
    "response_format_400": 400 mentioning response_format if the request has one, else "valid".

The payload is `payload=` if given, else built from the request's JSON schema (each enum key
gets its first option other than "none", strings get "scripted reply"), else from the last schema
this server saw (so a retry without `response_format` still gets a valid answer), else
{"reasoning": ..., "chosen_trajectory": "none"}. `latency_s` delays every answer.

Every request is recorded (`requests`: method, path, lower-cased headers, parsed JSON body,
behaviour), and `max_in_flight` is the peak number of requests handled at once.

Example:
    >>> import json, urllib.request
    >>> with ScriptedVLMServer(replies=["valid"], payload={"chosen_trajectory": "red"}) as server:
    ...     body = json.dumps({"model": "m", "messages": []}).encode()
    ...     req = urllib.request.Request(server.base_url + "/chat/completions", data=body)
    ...     reply = json.load(urllib.request.urlopen(req))
    >>> reply["choices"][0]["message"]["content"]
    '{"chosen_trajectory": "red"}'
    >>> len(server.requests)
    1

Change logs:
    0.1.0: first version.
"""

from __future__ import annotations

import copy
import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from eve_gym.verifiers.loopback import LoopbackChatServer

__all__ = ["BEHAVIOURS", "OUTCOMES", "Reply", "ScriptedVLMServer", "payload_from_schema"]

logger = logging.getLogger(__name__)

BEHAVIOURS = (
    "valid",
    "fenced",
    "prose",
    "trailing_comma",
    "malformed",
    "invalid_choice",
    "http500",
    "http400",
    "hang",
    "response_format_400",
)
#: what a VLM verifier reports for each scripted behaviour, ``(behaviour, parse_status, abstained)``
#: (with a client timeout shorter than the server's hang and one retry): the contract that every
#: VLM verifier's tests pin.
OUTCOMES = (
    ("valid", "ok", False),
    ("fenced", "ok", False),
    ("prose", "ok", False),
    ("trailing_comma", "repaired", False),
    ("malformed", "failed", True),
    ("invalid_choice", "failed", True),
    ("http500", "error", True),
    ("hang", "error", True),
)
DEFAULT_PAYLOAD = {"reasoning": "scripted reply", "chosen_trajectory": "none"}


@dataclass
class Reply:
    """One scripted answer: a behaviour, optionally its own payload and latency.

    Example:
        >>> Reply("fenced", payload={"chosen_trajectory": "red"}).behaviour
        'fenced'

    Change logs:
        0.1.0: first version.
    """

    behaviour: str = "valid"
    payload: dict[str, Any] | None = None
    latency_s: float | None = None

    def __post_init__(self) -> None:
        if self.behaviour not in BEHAVIOURS:
            raise ValueError(f"`behaviour` must be one of {BEHAVIOURS}, got {self.behaviour!r}")


ReplySpec = str | Reply | Callable[[dict[str, Any]], str]


def payload_from_schema(schema: dict[str, Any]) -> Any:
    """A value that satisfies a simple JSON schema (enums, strings, numbers, objects)."""
    if "enum" in schema:
        options = [o for o in schema["enum"] if o != "none"] or schema["enum"]
        return options[0]
    kind = schema.get("type", "string")
    kind = next((k for k in kind if k != "null"), "null") if isinstance(kind, list) else kind
    if kind == "object":
        return {k: payload_from_schema(v) for k, v in schema.get("properties", {}).items()}
    return {"string": "scripted reply", "integer": 0, "number": 0.0, "boolean": False}.get(kind)


def _invalidate(payload: dict[str, Any]) -> dict[str, Any]:
    return {
        k: (v if k == "reasoning" else _invalidate(v) if isinstance(v, dict) else "ultraviolet")
        for k, v in payload.items()
    }


class ScriptedVLMServer(LoopbackChatServer):
    """Loopback OpenAI-compatible server with scripted replies; use as a context manager.

    Example:
        >>> with ScriptedVLMServer(replies=["http500", "valid"]) as server:
        ...     server.base_url.startswith("http://127.0.0.1:")
        True

    Change logs:
        0.1.0: first version.
    """

    def __init__(
        self,
        replies: ReplySpec | Sequence[ReplySpec] = ("valid",),
        *,
        payload: dict[str, Any] | None = None,
        latency_s: float = 0.0,
        hang_s: float = 30.0,
        model: str = "scripted-vlm",
        api_key: str | None = None,
        cycle: bool = False,
    ) -> None:
        """Configure the script (the server starts on `start()` or `with`).

        Args:
            replies: one behaviour or a sequence, consumed one per chat request.
            payload: the JSON object "valid"-like behaviours answer with; None = from the schema.
            latency_s: delay before every answer, seconds.
            hang_s: how long "hang" waits; keep it above the client's timeout.
            model: the id `GET /v1/models` lists and replies carry.
            api_key: if set, requests without `Authorization: Bearer <api_key>` get 401.
            cycle: restart the script when it runs out instead of repeating its last entry.
        """
        specs = [replies] if isinstance(replies, (str, Reply)) or callable(replies) else list(replies)
        if not specs:
            raise ValueError("`replies` must hold at least one behaviour, got []")
        for spec in specs:
            if isinstance(spec, str) and spec not in BEHAVIOURS:
                raise ValueError(f"unknown behaviour {spec!r}; expected one of {BEHAVIOURS}")
        super().__init__(model=model, api_key=api_key)
        self.replies, self.payload, self.latency_s, self.hang_s = specs, payload, latency_s, hang_s
        self.cycle = cycle
        self._chat_count = 0
        self._last_schema: dict[str, Any] | None = None

    thread_name = "ScriptedVLMServer"

    # -- called from handler threads ------------------------------------------------------------

    def _next_spec(self) -> ReplySpec:
        with self._lock:
            i = self._chat_count
            self._chat_count += 1
        return (
            self.replies[i % len(self.replies)] if self.cycle else self.replies[min(i, len(self.replies) - 1)]
        )

    def _payload_for(self, request: dict[str, Any], reply: Reply) -> dict[str, Any]:
        if reply.payload is not None or self.payload is not None:
            return copy.deepcopy(reply.payload if reply.payload is not None else self.payload)
        schema = (request.get("response_format") or {}).get("json_schema", {}).get("schema")
        with self._lock:
            if schema:
                self._last_schema = schema
            schema = schema or self._last_schema
        return payload_from_schema(schema) if schema else dict(DEFAULT_PAYLOAD)

    def answer(self, request: dict[str, Any]) -> tuple[int, str, str]:
        """(status, content or error message, behaviour) for one chat request."""
        spec = self._next_spec()
        if callable(spec) and not isinstance(spec, Reply):
            self._closing.wait(self.latency_s)
            return 200, spec(request), "callable"
        reply = spec if isinstance(spec, Reply) else Reply(spec)
        self._closing.wait(self.latency_s if reply.latency_s is None else reply.latency_s)
        kind = reply.behaviour
        if kind == "response_format_400":
            if "response_format" in request:
                return 400, "'response_format' of type json_schema is not supported by this server", kind
            kind = "valid"
        if kind in ("http500", "http400"):
            return int(kind[4:]), f"scripted {kind[4:]} error", kind
        if kind == "hang":
            self._closing.wait(self.hang_s)
        payload = self._payload_for(request, reply)
        text = json.dumps(_invalidate(payload) if kind == "invalid_choice" else payload)
        content = {
            "fenced": f"Here is my answer.\n```json\n{text}\n```",
            "prose": f"Looking at the scene carefully, I decided.\n{text}\nI hope this helps the robot.",
            "trailing_comma": text[:-1] + ",}",
            "malformed": "The red path looks best to me, but I will not format this as JSON.",
        }.get(kind, text)
        return 200, content, reply.behaviour
