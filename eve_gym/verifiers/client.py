"""Async client for OpenAI-compatible chat servers (vLLM), with routing, retries and a concurrency cap.

`VLMClient.achat` sends one user message (images first, then the prompt) to
`{base_url}/chat/completions` and returns the reply text. Images are resized client-side so the
long side is `image_size` and both sides are multiples of 28 (Qwen-VL's 14 px patches merged
2x2), then sent as base64 PNG (or JPEG) data URLs. A JSON schema, when given, is requested through
`response_format={"type": "json_schema", ...}` (vLLM >= 0.12 removed `guided_json`); callers
state the schema in the prompt too. A server that answers 400 mentioning `response_format` is
asked once more without it, and the client remembers not to send it again.

Failure policy (each ends in `VLMRequestError`, which verifiers turn into an abstention):
    - HTTP 5xx and connection errors: retried up to `max_retries` times, with exponential
      backoff (`backoff_s`, doubled per retry), each retry routed afresh;
    - HTTP 4xx: not retried (the request itself is wrong);
    - timeout (no complete answer within `timeout_s`): not retried, so a hung server costs one
      `timeout_s` per call, not `(1 + max_retries)` of them;
    - a 200 whose body is not a chat completion ("bad_response"), whose content is empty
      ("empty") or longer than `max_reply_chars` ("oversized"): not retried.

Every abstention has one fault kind (`fault_kind`): timeout, connection, http_5xx, http_4xx,
bad_response, empty, oversized (client side), malformed, invalid_choice (the verifier's parse),
or error (anything else); `eve-eval` counts them per episode and in `summary.json`.

Routing: among several endpoints the request goes to the one with the fewest requests in flight
from this client; ties are broken round-robin. `max_concurrency` caps in-flight requests per
endpoint: one `asyncio.Semaphore` holds `max_concurrency` x endpoints slots and least-loaded routing
keeps each endpoint at or below `max_concurrency`, so each server added adds its room (with one cap
over all endpoints, two servers were measured no faster than one: `benchmarks/bench_verifiers.py`).

The API key is read from the environment variable `api_key_env` at each request and sent as
`Authorization: Bearer ...`; it is never stored on the client, logged, or put in an error.
The underlying `httpx.AsyncClient` is created lazily for each event loop (`verify()` runs a fresh
loop per call) and keeps no idle connections, so a loop that ends without `await client.aclose()`
leaks no sockets; closing is still the clean way to end (`verify()` and `async with` do it).

Example:
    >>> import asyncio, numpy as np
    >>> from eve_gym.testing import ScriptedVLMServer
    >>> with ScriptedVLMServer(replies=["valid"], payload={"answer": "yes"}) as server:
    ...     client = VLMClient([server.base_url], "scripted", image_size=56)
    ...     async def ask():
    ...         async with client:
    ...             return await client.achat("Is it red?", [np.zeros((64, 64, 3), np.uint8)], None)
    ...     result = asyncio.run(ask())
    >>> result.text, result.attempts
    ('{"answer": "yes"}', 1)

Change logs:
    0.1.0: first version.
    0.1.0: `max_concurrency` is per endpoint (it was over all endpoints).
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import os
import time
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import httpx
import numpy as np

__all__ = ["API_KEY_ENV", "FAULT_KINDS", "ChatResult", "VLMClient", "VLMRequestError", "api_key_headers",
           "encode_image", "fault_kind", "redact", "resize_for_vlm"]

logger = logging.getLogger(__name__)

PATCH = 28

API_KEY_ENV = "EVE_VLM_API_KEY"
"""The environment variable the VLM API key is read from (never a flag, a config field or a file)."""


def api_key_headers(env: str = API_KEY_ENV) -> dict[str, str]:
    """``{"Authorization": "Bearer <key>"}`` from the environment variable ``env``, ``{}`` when unset."""
    key = os.environ.get(env)
    return {"Authorization": f"Bearer {key}"} if key else {}


def redact(text: str, env: str = API_KEY_ENV) -> str:
    """``text`` with the API key (the value of ``env``) replaced by ``[REDACTED]``."""
    key = os.environ.get(env)
    return text.replace(key, "[REDACTED]") if key and len(key) >= 4 else text


FAULT_KINDS = ("timeout", "connection", "http_5xx", "http_4xx", "bad_response", "empty", "oversized",
               "malformed", "invalid_choice", "error")
"""Every kind `fault_kind` can return."""


def fault_kind(output: Any) -> str | None:
    """The fault behind an abstaining `VerifierOutput`; None for an answer or a deliberate "none".

    Example:
        >>> from eve_gym.verifiers.base import VerifierOutput
        >>> fault_kind(VerifierOutput("pivot", None, parse_status="error", error="http: HTTP 503 from x: busy"))
        'http_5xx'
        >>> fault_kind(VerifierOutput("pivot", None, parse_status="failed", error="invalid choice 'uv'"))
        'invalid_choice'
        >>> fault_kind(VerifierOutput("pivot", None, parse_status="abstain")) is None
        True
    """
    status, error = getattr(output, "parse_status", "ok"), str(getattr(output, "error", None) or "")
    if status == "error":
        kind = error.partition(":")[0]
        if kind == "http":
            return "http_5xx" if " 5" in error[:12] or "HTTP 5" in error else "http_4xx"
        if kind in ("timeout", "connection", "bad_response", "empty", "oversized"):
            return kind
        return "timeout" if error.startswith("timed out") else "error"
    if status == "failed":
        return "invalid_choice" if error.startswith(("invalid choice", "invalid action")) else "malformed"
    return None


@dataclass
class ChatResult:
    """One successful chat call.

    Attributes:
        text: the assistant message content.
        endpoint: the base URL that answered.
        latency_s: seconds from holding a concurrency slot to the answer, retries included.
        attempts: HTTP requests made (1 = first try succeeded).
    """

    text: str
    endpoint: str
    latency_s: float
    attempts: int


class VLMRequestError(RuntimeError):
    """A chat call that produced no reply; `kind` is "timeout", "connection", "http" or "bad_response"."""

    def __init__(
        self, kind: str, message: str, *, endpoint: str | None, attempts: int, status: int | None = None
    ):
        super().__init__(f"{kind}: {message}")
        self.kind, self.endpoint, self.attempts, self.status = kind, endpoint, attempts, status


def resize_for_vlm(image: np.ndarray, image_size: int | None) -> np.ndarray:
    """Resize so the long side is about `image_size` and both sides are multiples of 28.

    Args:
        image: (H, W, 3) uint8 RGB.
        image_size: target long side (a multiple of 28), or None to keep the image as is.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"`image` must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    if image_size is None:
        return image
    h, w = image.shape[:2]
    scale = image_size / max(h, w)
    new_h = max(PATCH, int(round(h * scale / PATCH)) * PATCH)
    new_w = max(PATCH, int(round(w * scale / PATCH)) * PATCH)
    if (new_h, new_w) == (h, w):
        return image
    interp = cv2.INTER_AREA if new_h * new_w < h * w else cv2.INTER_LINEAR
    return cv2.resize(image, (new_w, new_h), interpolation=interp)


def encode_image(image: np.ndarray, fmt: Literal["png", "jpeg"] = "png") -> str:
    """(H, W, 3) uint8 RGB -> `data:image/<fmt>;base64,...` URL."""
    ok, buf = cv2.imencode(f".{'jpg' if fmt == 'jpeg' else 'png'}", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("image encoding failed")
    return f"data:image/{fmt};base64,{base64.b64encode(buf.tobytes()).decode('ascii')}"


@dataclass
class _LoopState:
    http: httpx.AsyncClient
    semaphore: asyncio.Semaphore


class VLMClient:
    """OpenAI-compatible chat client; see the module docstring for the failure and routing policy.

    Not thread-safe: use one client per thread (each event loop gets its own HTTP client).

    Example:
        >>> VLMClient(["http://127.0.0.1:8000/v1", "http://127.0.0.1:8001/v1"], "qwen2.5-vl-7b")
        VLMClient(base_urls=['http://127.0.0.1:8000/v1', 'http://127.0.0.1:8001/v1'], model='qwen2.5-vl-7b')

    Change logs:
        0.1.0: first version.
    """

    def __init__(
        self,
        base_urls: list[str] | str,
        model: str,
        *,
        api_key_env: str = "EVE_VLM_API_KEY",
        timeout_s: float = 60.0,
        max_retries: int = 2,
        max_concurrency: int = 8,
        image_size: int | None = 448,
        temperature: float = 0.0,
        max_tokens: int = 1024,
        use_response_format: bool = True,
        backoff_s: float = 0.5,
        image_format: Literal["png", "jpeg"] = "png",
        max_reply_chars: int = 65536,
    ) -> None:
        """Create a client (no connection is opened until the first request).

        Args:
            base_urls: one or more server roots ending in `/v1`, e.g. "http://127.0.0.1:8000/v1".
            model: the served model name (vLLM's `--served-model-name`).
            api_key_env: environment variable holding the API key; unset = no Authorization header.
            timeout_s: hard limit on one HTTP attempt; raise it for long reasoning replies.
            max_retries: extra attempts after a 5xx or connection error.
            max_concurrency: in-flight requests per endpoint (`total_concurrency` over all of them);
                match each server's batch room.
            image_size: long side of images as sent (a multiple of 28), None = no resizing.
            temperature: sampling temperature; 0 makes replies repeatable.
            max_tokens: reply length cap; the reasoning text counts toward it.
            use_response_format: request schema-constrained JSON; set False for servers without it.
            backoff_s: first retry delay, doubled per retry.
            image_format: "png" (lossless overlays) or "jpeg" (smaller requests).
            max_reply_chars: longer reply bodies are refused unread ("oversized"): a runaway reply
                must not be parsed or stored in the audit log.
        """
        urls = [base_urls] if isinstance(base_urls, str) else list(base_urls)
        if not urls:
            raise ValueError("`base_urls` must name at least one server, got []")
        if timeout_s <= 0:
            raise ValueError(f"`timeout_s` must be > 0, got {timeout_s}")
        if max_retries < 0:
            raise ValueError(f"`max_retries` must be >= 0, got {max_retries}")
        if max_concurrency < 1:
            raise ValueError(f"`max_concurrency` must be >= 1, got {max_concurrency}")
        if image_size is not None and (image_size < PATCH or image_size % PATCH):
            raise ValueError(f"`image_size` must be a positive multiple of {PATCH}, got {image_size}")
        if max_reply_chars < 1:
            raise ValueError(f"`max_reply_chars` must be >= 1, got {max_reply_chars}")
        if image_format not in ("png", "jpeg"):
            raise ValueError(f"`image_format` must be 'png' or 'jpeg', got {image_format!r}")
        self.base_urls = [u.rstrip("/") for u in urls]
        self.model, self.api_key_env = model, api_key_env
        self.timeout_s, self.max_retries, self.max_concurrency = (
            float(timeout_s),
            max_retries,
            max_concurrency,
        )
        self.image_size, self.image_format = image_size, image_format
        self.temperature, self.max_tokens, self.backoff_s = temperature, max_tokens, backoff_s
        self.use_response_format = use_response_format
        self.max_reply_chars = int(max_reply_chars)
        self.in_flight = [0] * len(self.base_urls)
        self._rr = 0
        self._states: dict[asyncio.AbstractEventLoop, _LoopState] = {}

    def __repr__(self) -> str:
        return f"VLMClient(base_urls={self.base_urls!r}, model={self.model!r})"

    @property
    def total_concurrency(self) -> int:
        """In-flight requests allowed over all endpoints: `max_concurrency` per endpoint."""
        return self.max_concurrency * len(self.base_urls)

    async def __aenter__(self) -> VLMClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Close the HTTP client of the running event loop (a later call opens a new one)."""
        state = self._states.pop(asyncio.get_running_loop(), None)
        if state is not None:
            await state.http.aclose()

    def _state(self) -> _LoopState:
        loop = asyncio.get_running_loop()
        for old in [lp for lp in self._states if lp.is_closed()]:
            del self._states[old]  # NOTE: its loop is gone, so it cannot be closed; drop the reference
        if loop not in self._states:
            # NOTE: no keep-alive: a loop that ends without aclose() then leaves no open sockets
            # behind, and a TCP connect is nothing next to a VLM reply.
            limits = httpx.Limits(max_connections=None, max_keepalive_connections=0)
            http = httpx.AsyncClient(timeout=httpx.Timeout(self.timeout_s), limits=limits)
            self._states[loop] = _LoopState(http, asyncio.Semaphore(self.total_concurrency))
        return self._states[loop]

    def _pick_endpoint(self) -> int:
        """Fewest in-flight requests; ties go to the first one in round-robin order."""
        n = len(self.base_urls)
        order = [(self._rr + i) % n for i in range(n)]
        self._rr = (self._rr + 1) % n
        return min(order, key=lambda i: self.in_flight[i])

    def _headers(self) -> dict[str, str]:
        return api_key_headers(self.api_key_env)

    def _body(self, prompt: str, image_urls: list[str], json_schema: dict[str, Any] | None) -> dict[str, Any]:
        content: list[dict[str, Any]] = [{"type": "image_url", "image_url": {"url": u}} for u in image_urls]
        content.append({"type": "text", "text": prompt})
        body: dict[str, Any] = {
            "model": self.model,
            "messages": [{"role": "user", "content": content}],
            "temperature": self.temperature,
            "max_tokens": self.max_tokens,
        }
        if json_schema is not None and self.use_response_format:
            name = str(json_schema.get("title", "verifier_reply")).replace(" ", "_")
            body["response_format"] = {
                "type": "json_schema",
                "json_schema": {"name": name, "schema": json_schema},
            }
        return body

    async def achat(
        self, prompt: str, images: list[np.ndarray], json_schema: dict[str, Any] | None = None
    ) -> ChatResult:
        """Send one multimodal chat request and return the reply text.

        Args:
            prompt: the user text.
            images: (H, W, 3) uint8 RGB images, sent before the text in this order.
            json_schema: JSON schema of the expected reply, or None for free text.

        Raises:
            VLMRequestError: no reply (timeout, HTTP error, connection error, bad response body).
        """
        urls = [encode_image(resize_for_vlm(im, self.image_size), self.image_format) for im in images]
        state = self._state()
        async with state.semaphore:
            start, attempts, retries = time.perf_counter(), 0, 0
            while True:
                idx = self._pick_endpoint()
                attempts += 1
                sent_rf = json_schema is not None and self.use_response_format
                try:
                    text = await self._attempt(
                        state.http, idx, self._body(prompt, urls, json_schema), attempts
                    )
                    return ChatResult(text, self.base_urls[idx], time.perf_counter() - start, attempts)
                except VLMRequestError as err:
                    if err.status == 400 and sent_rf and "response_format" in str(err):
                        logger.warning(
                            "%s rejected response_format; retrying without it", self.base_urls[idx]
                        )
                        self.use_response_format = False
                        continue
                    if err.kind not in ("connection", "http") or (err.status or 500) < 500:
                        raise
                    if retries >= self.max_retries:
                        raise
                    retries += 1
                    logger.info("retry %d/%d after %s", retries, self.max_retries, err)
                    await asyncio.sleep(self.backoff_s * 2 ** (retries - 1))

    async def _attempt(self, http: httpx.AsyncClient, idx: int, body: dict[str, Any], attempts: int) -> str:
        url = self.base_urls[idx]
        self.in_flight[idx] += 1
        try:
            resp = await asyncio.wait_for(
                http.post(f"{url}/chat/completions", json=body, headers=self._headers()), self.timeout_s
            )
        except (asyncio.TimeoutError, httpx.TimeoutException):
            raise VLMRequestError(
                "timeout", f"no reply within {self.timeout_s} s", endpoint=url, attempts=attempts
            ) from None
        except httpx.TransportError as exc:
            raise VLMRequestError("connection", type(exc).__name__, endpoint=url, attempts=attempts) from None
        finally:
            self.in_flight[idx] -= 1
        if len(resp.content) > self.max_reply_chars + 4096:  # the JSON envelope around the content
            raise VLMRequestError(
                "oversized", f"reply of {len(resp.content)} bytes > {self.max_reply_chars}", endpoint=url,
                attempts=attempts, status=resp.status_code,
            )
        if resp.status_code != 200:
            detail = redact(resp.text[:300].replace("\n", " "), self.api_key_env)  # a server may echo headers
            msg = f"HTTP {resp.status_code} from {url}: {detail}"
            raise VLMRequestError("http", msg, endpoint=url, attempts=attempts, status=resp.status_code)
        try:
            content = resp.json()["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError):
            raise VLMRequestError(
                "bad_response", "not a chat completion", endpoint=url, attempts=attempts
            ) from None
        text = content if isinstance(content, str) or content is None else json.dumps(content)
        if not text or not text.strip():
            raise VLMRequestError("empty", "the reply has no content", endpoint=url, attempts=attempts)
        if len(text) > self.max_reply_chars:
            raise VLMRequestError(
                "oversized", f"reply of {len(text)} characters > {self.max_reply_chars}", endpoint=url,
                attempts=attempts,
            )
        return text
