"""A real OpenAI-compatible chat server on loopback, in a background thread: the HTTP scaffolding of the image-only
verifier backend (:mod:`eve_gym.verifiers.pixel_backend`) and of the scripted test server
(:class:`eve_gym.testing.vlm_server.ScriptedVLMServer`).

:class:`LoopbackChatServer` runs ``http.server.ThreadingHTTPServer`` on 127.0.0.1 (a free port, or ``port``). It
answers ``GET /v1/models`` with one model and ``POST /v1/chat/completions`` with what :meth:`~LoopbackChatServer.answer`
returns (a subclass's); every request is recorded (``requests``: method, path, lower-cased headers, parsed JSON
body, behaviour), and ``max_in_flight`` is the peak number of chat requests handled at once. With ``api_key`` set,
requests without ``Authorization: Bearer <api_key>`` get 401.

Example:
    >>> import json, urllib.request
    >>> class Echo(LoopbackChatServer):
    ...     def answer(self, request):
    ...         return 200, json.dumps({"chosen_trajectory": "red"}), "echo"
    >>> with Echo(model="echo") as server:
    ...     body = json.dumps({"model": "echo", "messages": []}).encode()
    ...     req = urllib.request.Request(server.base_url + "/chat/completions", data=body)
    ...     reply = json.load(urllib.request.urlopen(req))
    >>> reply["choices"][0]["message"]["content"], server.requests[0]["behaviour"]
    ('{"chosen_trajectory": "red"}', 'echo')
"""

from __future__ import annotations

import json
import logging
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

__all__ = ["LoopbackChatServer"]

logger = logging.getLogger(__name__)


class LoopbackChatServer:
    """Loopback OpenAI-compatible chat server; use as a context manager. Subclasses implement :meth:`answer`."""

    thread_name = "LoopbackChatServer"

    def __init__(self, *, model: str, api_key: str | None = None, port: int = 0) -> None:
        self.model, self.api_key, self.port = model, api_key, port
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._requests: list[dict[str, Any]] = []
        self._in_flight, self.max_in_flight = 0, 0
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

    def start(self):
        handler = type("_Handler", (_Handler,), {"owner": self})
        self._httpd = _HTTPServer(("127.0.0.1", self.port), handler)
        self._thread = threading.Thread(
            target=self._httpd.serve_forever,
            kwargs={"poll_interval": 0.05},
            name=self.thread_name,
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

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- called from handler threads ------------------------------------------------------------

    def answer(self, request: dict[str, Any]) -> tuple[int, str, str]:
        """(status, content or error message, behaviour) for one chat request."""
        raise NotImplementedError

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
    owner: LoopbackChatServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - stdlib signature
        logger.debug("loopback server: " + format, *args)

    def _send(self, status: int, obj: dict[str, Any]) -> None:
        data = json.dumps(obj).encode()
        try:
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):
            logger.debug("loopback server: client went away before the reply")

    def _authorised(self) -> bool:
        key = self.owner.api_key
        if key is None or self.headers.get("Authorization") == f"Bearer {key}":
            return True
        self._send(401, {"error": {"message": "invalid API key", "type": "authentication_error", "code": 401}})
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
        "id": f"chatcmpl-loopback-{time.monotonic_ns()}",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": model,
        "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
        "usage": {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0},
    }
