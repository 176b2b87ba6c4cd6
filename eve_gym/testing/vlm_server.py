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
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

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


class ScriptedVLMServer:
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
        self.replies, self.payload, self.latency_s, self.hang_s = specs, payload, latency_s, hang_s
        self.model, self.api_key, self.cycle = model, api_key, cycle
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._requests: list[dict[str, Any]] = []
        self._chat_count, self._in_flight, self.max_in_flight = 0, 0, 0
        self._last_schema: dict[str, Any] | None = None
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    @property
    def base_url(self) -> str:
        """ "http://127.0.0.1:PORT/v1"."""
        if self._httpd is None:
            raise RuntimeError("the server is not running; call start() or use `with`")
        return f"http://127.0.0.1:{self._httpd.server_address[1]}/v1"

    @property
    def requests(self) -> list[dict[str, Any]]:
        """Copies of the requests received so far, in arrival order."""
        with self._lock:
            return list(self._requests)

    def start(self) -> ScriptedVLMServer:
        handler = type("_Handler", (_Handler,), {"owner": self})
        self._httpd = _HTTPServer(("127.0.0.1", 0), handler)
        self._thread = threading.Thread(
            target=self._httpd.serve_forever,
            kwargs={"poll_interval": 0.05},
            name="ScriptedVLMServer",
            daemon=True,
        )
        self._thread.start()
        return self

    def close(self) -> None:
        self._closing.set()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> ScriptedVLMServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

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

    def record(self, entry: dict[str, Any]) -> None:
        with self._lock:
            self._requests.append(entry)

    def enter(self) -> None:
        with self._lock:
            self._in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self._in_flight)

    def leave(self) -> None:
        with self._lock:
            self._in_flight -= 1


class _HTTPServer(ThreadingHTTPServer):
    request_queue_size = 128  # NOTE: the default backlog of 5 stalls bursts of concurrent connects by ~1 s


class _Handler(BaseHTTPRequestHandler):
    owner: ScriptedVLMServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - stdlib signature
        logger.debug("scripted server: " + format, *args)

    def _send(self, status: int, obj: dict[str, Any]) -> None:
        data = json.dumps(obj).encode()
        try:
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):
            logger.debug("scripted server: client went away before the reply")

    def _authorised(self) -> bool:
        key = self.owner.api_key
        if key is None or self.headers.get("Authorization") == f"Bearer {key}":
            return True
        self._send(
            401, {"error": {"message": "invalid API key", "type": "authentication_error", "code": 401}}
        )
        return False

    def do_GET(self) -> None:  # noqa: N802 - stdlib naming
        self.owner.record(
            {
                "method": "GET",
                "path": self.path,
                "headers": {k.lower(): v for k, v in self.headers.items()},
                "json": None,
            }
        )
        if not self._authorised():
            return
        if self.path.rstrip("/").endswith("/v1/models"):
            self._send(
                200,
                {
                    "object": "list",
                    "data": [{"id": self.owner.model, "object": "model", "owned_by": "eve_gym"}],
                },
            )
        else:
            self._send(404, {"error": {"message": f"no route {self.path}", "code": 404}})

    def do_POST(self) -> None:  # noqa: N802 - stdlib naming
        raw = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        try:
            body = json.loads(raw or b"{}")
        except json.JSONDecodeError:
            body = None
        entry = {
            "method": "POST",
            "path": self.path,
            "headers": {k.lower(): v for k, v in self.headers.items()},
            "json": body,
        }
        self.owner.record(entry)  # NOTE: at arrival, so a request still hanging is already visible
        if not self.path.rstrip("/").endswith("/chat/completions") or not isinstance(body, dict):
            self._send(404 if isinstance(body, dict) else 400, {"error": {"message": "bad route or body"}})
            return
        if not self._authorised():
            return
        self.owner.enter()
        try:
            status, content, entry["behaviour"] = self.owner.answer(body)
        finally:
            self.owner.leave()
        if status != 200:
            self._send(status, {"error": {"message": content, "type": "BadRequestError", "code": status}})
            return
        self._send(200, _completion(self.owner.model, content))


def _completion(model: str, content: str) -> dict[str, Any]:
    return {
        "id": f"chatcmpl-scripted-{time.monotonic_ns()}",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": model,
        "choices": [
            {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}
        ],
        "usage": {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0},
    }
