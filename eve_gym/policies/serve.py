"""``eve-serve-policy``: serves any ChunkPolicy over a websocket speaking openpi's policy-server protocol.

Examples::

    eve-serve-policy --policy PickCube-v1-diffusion --port 8765
    eve-eval --preset smoke --policy ws://127.0.0.1:8765

The protocol (``docs/remote_policy.md``, field names in :mod:`eve_gym.policies.wire`): on connect the
server sends one binary msgpack map, its metadata; then it answers each binary request with one binary
reply. A request without ``"eve/method"`` is openpi's plain ``infer``: ``{"observation/state": (O, D)}``
-> ``{"actions": (H, A)}``, so openpi's ``WebsocketClientPolicy`` gets a chunk unchanged. EVE's
extension adds ``"eve/method": "sample"`` (K candidates in one call) and ``"guided_sample"`` (guidance
toward a reference), with the caller's random state in the request. A bad request is answered with a
text frame (openpi's error convention, one line naming the problem, never a traceback) and the
connection stays open.

Hostile clients are bounded: a frame above ``max_frame_bytes`` closes that connection (close code 1009,
"frame ... exceeds limit"), a request may ask for at most :data:`MAX_NUM_SAMPLES` candidates, at most
``max_connections`` clients are served at once (more get HTTP 503), and a server bound to anything
but loopback needs a ``token`` that every client sends as openpi's ``Authorization: Api-Key <token>``
header (else HTTP 401).
"""
from __future__ import annotations

import asyncio
import dataclasses
import hmac
import http
import ipaddress
import json
import logging
import threading
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eve_gym.policies import fields, wire

__all__ = ["MAX_NUM_SAMPLES", "PolicyServer", "TOKEN_ENV", "declared_inputs", "is_loopback"]

logger = logging.getLogger(__name__)

#: the most candidates one request may ask for (bounds the memory a request can make the server take).
MAX_NUM_SAMPLES = 1024
#: the environment variable eve-serve-policy and RemoteChunkPolicy read the token from.
TOKEN_ENV = "EVE_POLICY_TOKEN"


def is_loopback(host: str) -> bool:
    """Whether ``host`` binds this machine only (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class RequestError(ValueError):
    """A request the protocol does not allow (names the field and the value)."""


def _array(req: dict, key: str, ndim: tuple[int, ...], kind: str = "f") -> np.ndarray:
    if key not in req:
        raise RequestError(f"request has no {key!r}")
    x = req[key]
    if not isinstance(x, np.ndarray):
        raise RequestError(f"{key!r} must be a numpy array, got {type(x).__name__}")
    if x.ndim not in ndim:
        raise RequestError(f"{key!r} must have {' or '.join(map(str, ndim))} dims, got shape {x.shape}")
    if kind == "f" and x.dtype.kind not in "fiu":
        raise RequestError(f"{key!r} must be a float array, got dtype {x.dtype}")
    if kind == "b" and x.dtype.kind != "b":
        raise RequestError(f"{key!r} must be a bool array, got dtype {x.dtype}")
    return x


def _int(req: dict, key: str, low: int, default: int | None = None) -> int | None:
    v = req.get(key, default)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < low:
        raise RequestError(f"{key!r} must be an int >= {low}, got {v!r}")
    return int(v)


class PolicyServer:
    """Serves one ChunkPolicy to any number of websocket clients; requests run one at a time.

    The policy call runs in a worker thread (the event loop keeps answering pings) under a lock, so
    concurrent clients are served in turn. Requests that carry no random state draw from the
    server's own generator (seeded by ``seed``), so plain ``infer`` calls differ from one another.

    Example:
        >>> from eve_gym.testing import ScriptedPolicy
        >>> server = PolicyServer(ScriptedPolicy(chunk_size=4, n_action_steps=2), name="scripted")
        >>> reply = server.handle({"observation/state": np.zeros((1, 2), np.float32)})
        >>> reply["actions"].shape, server.metadata["eve/methods"]
        ((4, 2), ['infer', 'sample', 'guided_sample'])

    Change logs:
        v0.1.0: added.
    """

    def __init__(self, policy, *, name: str = "", host: str = "127.0.0.1", port: int = 0, seed: int = 0,
                 calibration: dict | None = None, image_size: int | None = None,
                 methods: Sequence[str] | None = None, token: str | None = None,
                 max_frame_bytes: int = 64 * 2**20, max_connections: int = 64) -> None:
        if not callable(getattr(policy, "sample", None)):
            raise TypeError(f"`policy` must implement ChunkPolicy.sample, got {type(policy).__name__}")
        if not is_loopback(host) and not token:
            raise ValueError(f"binding {host!r} (not loopback) needs a token that clients send as "
                             f"'Authorization: Api-Key <token>': pass --token or set {TOKEN_ENV}")
        if max_frame_bytes < 1024 or max_connections < 1:
            raise ValueError(f"`max_frame_bytes` must be >= 1024 and `max_connections` >= 1, got "
                             f"{max_frame_bytes}, {max_connections}")
        self.token = token or None
        self.max_frame_bytes, self.max_connections = int(max_frame_bytes), int(max_connections)
        self.num_connections = 0
        self.policy, self.host, self.port = policy, host, int(port)
        self.inputs = declared_inputs(policy, image_size=image_size)
        #: the policy reads the named fields itself (an adapter), rather than a flat history
        self.takes_fields = isinstance(getattr(policy, "inputs", None), dict)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.num_requests = 0
        self.num_errors = 0
        folder = getattr(policy, "checkpoint_dir", None)
        if calibration is None and folder and (Path(folder) / "calibration.json").is_file():
            calibration = json.loads((Path(folder) / "calibration.json").read_text())
        offered = ["infer", "sample"] + (["guided_sample"] if callable(getattr(policy, "guided_sample", None)) else [])
        if methods is not None and ("infer" not in methods or set(methods) - set(offered)):
            raise ValueError(f"`methods` must include 'infer' and be among {offered}, got {list(methods)}")
        methods = [m for m in offered if methods is None or m in methods]
        self.metadata: dict[str, Any] = {
            wire.META_PROTOCOL: wire.PROTOCOL_VERSION,
            wire.META_SERVER_ID: uuid.uuid4().hex,
            wire.META_POLICY: name or str(folder or type(policy).__name__),
            wire.META_METADATA: dataclasses.asdict(policy.metadata),
            wire.META_METHODS: methods,
            wire.META_RNG: [wire.RNG_GENERATOR_STATE, wire.RNG_SEED, wire.RNG_NOISE],
        }
        if self.inputs is not None:
            self.metadata[wire.META_INPUTS] = {k: v.to_dict() for k, v in self.inputs.items()}
        if calibration is not None:
            self.metadata[wire.META_CALIBRATION] = calibration
        if getattr(policy, "card", None):
            self.metadata[wire.META_CARD] = policy.card
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._startup_error: BaseException | None = None

    # ------------------------------------------------------------------ protocol
    def handle(self, req: dict) -> dict:
        """Answers one decoded request (see the module docstring); raises :class:`RequestError`."""
        if not isinstance(req, dict):
            raise RequestError(f"a request must be a msgpack map, got {type(req).__name__}")
        method = req.get(wire.METHOD)
        if method not in (None, "sample", "guided_sample"):
            raise RequestError(f"{wire.METHOD!r} must be absent, 'sample' or 'guided_sample', got {method!r}")
        if method == "guided_sample" and not callable(getattr(self.policy, "guided_sample", None)):
            raise RequestError(f"{wire.METHOD!r}='guided_sample': this policy has no denoiser to guide")
        if method is not None and method not in self.metadata[wire.META_METHODS]:
            raise RequestError(f"{wire.METHOD!r}={method!r}: this server offers {self.metadata[wire.META_METHODS]}")
        hist, unbatched = self._observation(req, method)
        generator = self._generator(req)
        noise = None
        if wire.NOISE in req:
            noise = torch.from_numpy(np.array(_array(req, wire.NOISE, (2, 3) if method is None else (3, 4)),
                                              dtype=np.float32))
            if method is None:  # openpi's infer(obs, noise=...): ([B,] H, A) -> (B, 1, H, A)
                b = len(next(v for v in hist.values() if isinstance(v, np.ndarray))) if isinstance(hist, dict) \
                    else hist.shape[0]
                if noise.numel() != b * noise.shape[-2] * noise.shape[-1]:
                    raise RequestError(f"{wire.NOISE!r} of shape {tuple(noise.shape)} does not fit {b} env(s)")
                noise = noise.reshape(b, 1, *noise.shape[-2:])
        reply: dict[str, Any] = {}
        if method is None:
            actions = self.policy.sample(hist, 1, generator=generator, noise=noise)[:, 0]
            reply[wire.ACTIONS] = _np(actions[0] if unbatched else actions)
        elif method == "sample":
            k = _int(req, wire.NUM_SAMPLES, 1)
            if k is None:
                raise RequestError(f"{wire.METHOD!r}='sample' needs {wire.NUM_SAMPLES!r}")
            if k > MAX_NUM_SAMPLES:
                raise RequestError(f"{wire.NUM_SAMPLES!r} must be <= {MAX_NUM_SAMPLES}, got {k}")
            reply[wire.ACTIONS] = _np(self.policy.sample(hist, k, generator=generator, noise=noise))
        else:
            ref = torch.from_numpy(np.array(_array(req, wire.REFERENCE, (3,)), dtype=np.float32))
            mask = torch.from_numpy(np.array(_array(req, wire.MASK, (3,), "b"))) if wire.MASK in req else None
            scale = req.get(wire.GUIDANCE_SCALE)
            if isinstance(scale, bool) or not isinstance(scale, (int, float, np.floating, np.integer)):
                raise RequestError(f"{wire.GUIDANCE_SCALE!r} must be a number, got {scale!r}")
            out = self.policy.guided_sample(hist, ref, guidance_scale=float(scale),
                                            guidance_steps=_int(req, wire.GUIDANCE_STEPS, 1), mask=mask,
                                            generator=generator, noise=noise)
            reply[wire.ACTIONS] = _np(out.actions)
            reply[wire.MAX_ABS] = _np(out.max_abs)
        if wire.GENERATOR_STATE in req:
            reply[wire.GENERATOR_STATE] = generator.get_state().numpy()
        return reply

    def _observation(self, req: dict, method: str | None):
        """The policy's observation (a (B, O, D) tensor, or an adapter's batched fields) and whether the
        request was unbatched. Named fields are read when the request carries a declared image (or the
        policy reads fields); otherwise ``observation/state`` is the flat history (old clients)."""
        named = self.inputs is not None and (self.takes_fields or any(
            s.type == fields.IMAGE and s.key in req for s in self.inputs.values()))
        if not named:
            state = _array(req, wire.OBS_STATE, (2, 3) if method is None else (3,))
            hist = torch.from_numpy(np.array(state, dtype=np.float32))
            return (hist[None], True) if hist.ndim == 2 else (hist, False)
        try:
            batch = fields.validate_fields(req, self.inputs, batched=True if method else None)
        except ValueError as e:
            raise RequestError(str(e)) from None
        obs = {k: (req[k] if batch is not None or s.type == fields.PROMPT else req[k][None])
               for k, s in self.inputs.items()}
        if self.takes_fields:
            return obs, batch is None
        flat = fields.flat_from_fields(obs, self.inputs, self.policy.layout)
        return torch.from_numpy(flat), batch is None

    def _generator(self, req: dict) -> torch.Generator:
        if wire.GENERATOR_STATE in req:
            state = _array(req, wire.GENERATOR_STATE, (1,), kind="u")
            if state.dtype != np.uint8:
                raise RequestError(f"{wire.GENERATOR_STATE!r} must be uint8, got dtype {state.dtype}")
            g = torch.Generator()
            try:
                g.set_state(torch.from_numpy(np.array(state)))
            except RuntimeError as e:
                raise RequestError(f"{wire.GENERATOR_STATE!r} is not a torch CPU generator state: {e}") from None
            return g
        if wire.SEED in req:
            return torch.Generator().manual_seed(_int(req, wire.SEED, 0))
        return self.generator

    def _answer(self, message: bytes | str) -> bytes | str:
        """One frame in, one frame out: a binary reply, or a text frame with the error."""
        t0 = time.monotonic()
        try:
            if isinstance(message, str):
                raise RequestError("requests must be binary msgpack frames, got a text frame")
            try:
                req = wire.unpackb(message)
            except Exception as e:  # noqa: BLE001 - any undecodable frame is the client's error
                raise RequestError(f"undecodable msgpack request: {type(e).__name__}: {e}") from None
            with self._lock:
                self.num_requests += 1
                reply = self.handle(req)
            reply[wire.SERVER_TIMING] = {"infer_ms": (time.monotonic() - t0) * 1000.0}
            return wire.packb(reply)
        except Exception as e:  # noqa: BLE001 - an error is a text frame; the server keeps serving
            self.num_errors += 1
            if not isinstance(e, (RequestError, ValueError, TypeError)):
                logger.exception("request failed")  # the traceback stays in the server's log
            first = (str(e).strip().splitlines() or [""])[0][:500]
            return f"eve-serve-policy: {type(e).__name__}: {first}"

    # ------------------------------------------------------------------ serving
    async def _handler(self, ws) -> None:
        import websockets  # noqa: PLC0415  optional extra: remote (websockets)

        logger.info("connection from %s", ws.remote_address)
        self.num_connections += 1
        try:
            await ws.send(wire.packb(self.metadata))
            async for message in ws:
                await ws.send(await asyncio.to_thread(self._answer, message))
        except websockets.ConnectionClosed:
            pass
        finally:
            self.num_connections -= 1
        logger.info("connection from %s closed", ws.remote_address)

    def _process_request(self, connection, request):
        """Before the handshake: ``/healthz``; the connection limit; the token."""
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.num_connections >= self.max_connections:
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE,
                                      f"eve-serve-policy: {self.max_connections} clients already connected\n")
        if self.token is not None:
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Api-Key {self.token}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED,
                                          "eve-serve-policy: missing or wrong 'Authorization: Api-Key' header\n")
        return None

    async def serve(self) -> None:
        """Serves until :meth:`close` (or the task is cancelled)."""
        from websockets.asyncio.server import serve  # noqa: PLC0415  optional extra: remote (websockets)

        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        # no keepalive pings (as RemoteChunkPolicy): requests carry their own timeouts on the client
        async with serve(self._handler, self.host, self.port, compression=None, max_size=self.max_frame_bytes,
                         ping_interval=None, process_request=self._process_request) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def serve_forever(self) -> None:
        asyncio.run(self.serve())

    def start(self, timeout_s: float = 30.0) -> PolicyServer:
        """Serves from a background thread; returns once the port is bound (``self.port``)."""
        def run() -> None:
            try:
                asyncio.run(self.serve())
            except BaseException as e:  # noqa: BLE001 - reported to start()
                self._startup_error = e
                self._ready.set()

        self._thread = threading.Thread(target=run, name="eve-serve-policy", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s) or self._startup_error is not None:
            raise RuntimeError(f"eve-serve-policy did not start on {self.host}:{self.port}: {self._startup_error}")
        return self

    def close(self) -> None:
        """Stops serving and closes every connection (a background server's thread is joined)."""
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout=10)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def declared_inputs(policy, *, image_size: int | None = None) -> dict[str, fields.InputSpec] | None:
    """The observation fields a served policy reads (``eve/inputs``): an adapter's own ``inputs``; a
    pixel policy's camera image, proprioception and prompt; a state policy's flat state; else None."""
    own = getattr(policy, "inputs", None)
    if isinstance(own, dict):
        return own
    layout, meta = getattr(policy, "layout", None), getattr(policy, "metadata", None)
    if layout is not None and hasattr(layout, "proprio_dim") and meta is not None:
        return fields.pixel_inputs(layout, meta.n_obs_steps, image_size=image_size)
    if image_size is not None:
        raise ValueError(f"`image_size` needs a pixel policy; {type(policy).__name__} reads no image")
    dim = getattr(getattr(policy, "config", None), "obs_dim_raw", None)
    return fields.state_inputs(dim, meta.n_obs_steps) if dim and meta is not None else None


def _np(x: torch.Tensor) -> np.ndarray:
    """float32 (or the tensor's own non-float dtype) numpy copy of ``x`` on the CPU."""
    a = x.detach().cpu().numpy()
    return a.astype(np.float32, copy=False) if a.dtype.kind == "f" else a
