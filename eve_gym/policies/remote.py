"""RemoteChunkPolicy: a ChunkPolicy served by another process or machine (``eve-serve-policy`` or any
server speaking the protocol of ``docs/remote_policy.md``)."""
from __future__ import annotations

import logging
import os
import threading
import time
from urllib.parse import parse_qsl, urlsplit, urlunsplit

import numpy as np
import torch

from eve_gym.policies import fields, wire
from eve_gym.policies.base import GuidedSampleOutput, PolicyMetadata

#: the environment variable the token is read from when none is passed (eve_gym.policies.serve.TOKEN_ENV).
TOKEN_ENV = "EVE_POLICY_TOKEN"

__all__ = ["RemoteChunkPolicy", "RemotePolicyError"]

logger = logging.getLogger(__name__)

#: query parameters of a ``ws://`` url that set RemoteChunkPolicy's keyword arguments.
URL_OPTIONS = {"timeout_s": float, "connect_timeout_s": float, "max_retries": int, "backoff_s": float}


class RemotePolicyError(RuntimeError):
    """The policy server could not answer: unreachable, timed out or dropped past the retries, or it
    answered with an error. Raised, never hung: the evaluation runner records it as an episode error."""


class RemoteChunkPolicy:
    """A :class:`~eve_gym.policies.base.ChunkPolicy` whose ``sample`` / ``guided_sample`` run on a
    websocket policy server.

    One request per call: ``sample(obs_history, K)`` sends ``{"observation/state": (B, O, D),
    "eve/method": "sample", "eve/num_samples": K}`` and gets (B, K, H, A) back. The caller's
    ``torch.Generator`` travels with the request (its state, ``"eve/generator_state"``) and comes back
    advanced, so the candidates equal the in-process policy's for the same seed and a retried request
    returns the same chunks. A server that offers only ``"eve/seed"`` gets a seed drawn from the
    generator (reproducible between remote runs, not against in-process). A server that implements only
    openpi's plain ``infer`` gets B x K calls of ``{"observation/state": (O, D), "eve/seed": s}``
    (candidates differ by the server's noise), or, when it lists ``"noise"`` in ``eve/rng`` (openpi's
    ``infer(obs, noise=...)``), ``"eve/noise": (H, A)`` slices of the in-process initial noise, so a
    deterministic sampler gives the in-process candidates; it has no ``guided_sample`` (the attribute is absent, so
    GuidedIncorporation asks for a denoiser-free incorporator: select / override / average).

    Named observation fields: a server that declares ``eve/inputs`` (camera images, state, prompt:
    :mod:`eve_gym.policies.fields`) gets each request built from those keys out of the flat history
    and the env bound by :meth:`bind_env` (``make_steered`` binds it; a field the env cannot give is
    refused there, in one line naming the key). A server that declares none gets ``observation/state``.

    Failures are counted in :attr:`stats` and logged: a request that times out or whose connection
    drops is retried on a new connection up to ``max_retries`` times (exponential backoff from
    ``backoff_s``); a server that comes back with a new ``"eve/server_id"`` counts as a restart (it must
    serve the same policy metadata). Past the retries, or on an error reply, :class:`RemotePolicyError`
    is raised, so the worst case of one call is bounded by
    ``(max_retries + 1) * (connect_timeout_s + timeout_s) + backoff``.

    ``token`` (default: the ``EVE_POLICY_TOKEN`` environment variable) is sent as openpi's
    ``Authorization: Api-Key <token>`` header, which a server bound off loopback requires; a refused
    token is a :class:`RemotePolicyError` at once (not retried).

    ``url`` may carry these options as a query string, e.g.
    ``ws://127.0.0.1:8765?timeout_s=5&max_retries=1`` (what ``load_policy`` / ``eve-eval --policy``
    pass on).

    Attributes:
        metadata: the server's PolicyMetadata.
        server_metadata: the whole metadata map the server sent on connect.
        calibration: the checkpoint's calibration.json as sent by the server (STAC thresholds), or None.
        checkpoint_dir: None (the checkpoint is on the server); ``card``: the server's card or {}.
        stats: counters ``requests``, ``retries``, ``timeouts``, ``disconnects``, ``connect_failures``,
            ``reconnects``, ``server_restarts``, ``server_errors``, ``bad_replies`` (a reply of the
            wrong shape or dtype, or with non-finite values: the stack's fallback acted).
        inputs: the observation fields the server declares (``eve/inputs``), or None (flattened state).
        env_fields: what the bound env gives (:meth:`bind_env`), or None.
        last_server_timing: the ``"server_timing"`` map of the last reply (``infer_ms``), if the server sent one.

    Example:
        >>> from eve_gym.policies.serve import PolicyServer
        >>> from eve_gym.testing import ScriptedPolicy
        >>> with PolicyServer(ScriptedPolicy(chunk_size=4, n_action_steps=2)) as server:
        ...     policy = RemoteChunkPolicy(server.url)
        ...     chunks = policy.sample(torch.zeros(3, 1, 2), 5, generator=torch.Generator().manual_seed(0))
        ...     policy.close()
        >>> tuple(chunks.shape), policy.metadata.chunk_size, policy.stats["requests"]
        ((3, 5, 4, 2), 4, 1)

    Change logs:
        v0.1.0: added.
    """

    def __init__(self, url: str, *, timeout_s: float = 60.0, connect_timeout_s: float = 10.0,
                 max_retries: int = 3, backoff_s: float = 0.5, metadata: PolicyMetadata | None = None,
                 token: str | None = None) -> None:
        parts = urlsplit(url)
        try:
            port = parts.port
        except ValueError:
            port = None
        if parts.scheme not in ("ws", "wss") or not parts.hostname or port is None:
            raise ValueError(f"`url` must be ws://host:port or wss://host:port, got {url!r}")
        opts = {"timeout_s": timeout_s, "connect_timeout_s": connect_timeout_s, "max_retries": max_retries,
                "backoff_s": backoff_s}
        for key, value in parse_qsl(parts.query):
            if key not in URL_OPTIONS:
                raise ValueError(f"`url` option {key!r} is unknown; known: {sorted(URL_OPTIONS)}")
            try:
                opts[key] = URL_OPTIONS[key](value)
            except ValueError:
                raise ValueError(f"`url` option {key}={value!r} is not a {URL_OPTIONS[key].__name__}") from None
        for key in ("timeout_s", "connect_timeout_s"):
            if not opts[key] > 0:
                raise ValueError(f"`{key}` must be > 0, got {opts[key]}")
        if opts["max_retries"] < 0 or opts["backoff_s"] < 0:
            raise ValueError(f"`max_retries` and `backoff_s` must be >= 0, got {opts['max_retries']}, "
                             f"{opts['backoff_s']}")
        self.url = urlunsplit((parts.scheme, parts.netloc, parts.path, "", ""))
        # openpi's header; the token is never put in the url (it would land in logs and records)
        self._token = token if token is not None else os.environ.get(TOKEN_ENV) or None
        self.timeout_s, self.connect_timeout_s = float(opts["timeout_s"]), float(opts["connect_timeout_s"])
        self.max_retries, self.backoff_s = int(opts["max_retries"]), float(opts["backoff_s"])
        self.stats = {k: 0 for k in ("requests", "retries", "timeouts", "disconnects", "connect_failures",
                                     "reconnects", "server_restarts", "server_errors", "bad_replies")}
        self._ws = None
        self._lock = threading.RLock()
        self._server_id: str | None = None
        self.server_metadata: dict = {}
        self.last_server_timing: dict | None = None
        self._with_retries(lambda: None, "connecting")
        meta = self.server_metadata.get(wire.META_METADATA)
        if metadata is None and not isinstance(meta, dict):
            raise RemotePolicyError(f"{self.url} sent no {wire.META_METADATA!r} in its metadata (not an "
                                    "eve-serve-policy server?): pass `metadata=` (a PolicyMetadata)")
        try:
            self.metadata = metadata or PolicyMetadata(**{k: tuple(v) if isinstance(v, list) else v
                                                          for k, v in meta.items()})
        except TypeError as e:
            raise RemotePolicyError(f"{self.url}: bad {wire.META_METADATA!r} {meta!r}: {e}") from None
        self.methods = tuple(self.server_metadata.get(wire.META_METHODS, ("infer",)))
        self.rng = tuple(self.server_metadata.get(wire.META_RNG, ()))
        self.calibration = self.server_metadata.get(wire.META_CALIBRATION)
        self.card = self.server_metadata.get(wire.META_CARD) or {}
        self.checkpoint_dir = None
        self.inputs: dict[str, fields.InputSpec] | None = None
        if wire.META_INPUTS in self.server_metadata:
            try:
                self.inputs = fields.parse_inputs(self.server_metadata[wire.META_INPUTS])
            except ValueError as e:
                raise RemotePolicyError(f"{self.url}: bad {wire.META_INPUTS!r}: {e}") from None
        self.env_fields: fields.EnvFields | None = None

    # ------------------------------------------------------------------ named observation fields
    def bind_env(self, env, *, instruction: str | None = None) -> None:
        """Tells the policy what ``env`` observes (its flat layout, cameras, instruction), so that
        requests carry the fields the server declares; ``make_steered`` calls it. Raises ValueError,
        one line naming the key, when the env cannot give a declared field."""
        self.bind_fields(fields.env_fields(env, instruction))

    def bind_fields(self, env_fields: fields.EnvFields) -> None:
        """As :meth:`bind_env`, from an :class:`~eve_gym.policies.fields.EnvFields`."""
        if self.inputs is not None:
            fields.check_inputs(self.inputs, env_fields, self.metadata.n_obs_steps)
        self.env_fields = env_fields

    def _obs(self, hist: np.ndarray, batched: bool = True) -> dict:
        """The observation fields of a request from the flat history (B, O, D)."""
        if self.inputs is None:  # the flattened-state protocol (servers that declare no inputs)
            return {wire.OBS_STATE: hist if batched else hist[0]}
        env = self.env_fields
        if env is None:
            needs = [k for k, s in self.inputs.items() if s.type != fields.STATE]
            if needs:
                raise RemotePolicyError(f"{self.url} declares the inputs {needs}: call bind_env(env) first "
                                        "(make_steered does) so the request can be built from the env")
            env = fields.EnvFields(hist.shape[-1])
        return fields.build_fields(self.inputs, hist, env, batched=batched)

    # ------------------------------------------------------------------ ChunkPolicy
    def sample(self, obs_history: torch.Tensor, num_samples: int, *,
               generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """(B, K, H, A) float32 chunks from the server (one request; B x K plain infers without "sample")."""
        if num_samples < 1:
            raise ValueError(f"`num_samples` must be >= 1, got {num_samples}")
        hist = _np(obs_history)
        if hist.ndim != 3:
            raise ValueError(f"`obs_history` must be (B, O, D), got {tuple(hist.shape)}")
        if "sample" not in self.methods:
            if noise is not None and wire.RNG_NOISE not in self.rng:
                raise ValueError(f"`noise` needs a server with 'sample' or that takes {wire.NOISE!r}; {self.url} "
                                 f"offers {list(self.methods)}, rng {list(self.rng)}")
            return self._sample_by_infer(hist, num_samples, generator, noise).to(obs_history.device)
        req = {**self._obs(hist), wire.METHOD: "sample", wire.NUM_SAMPLES: int(num_samples)}
        if noise is not None:
            req[wire.NOISE] = _np(noise)
        reply = self._call(req, generator)
        out = self._actions(reply, (hist.shape[0], num_samples, self.metadata.chunk_size, self.metadata.action_dim))
        return out.to(obs_history.device)

    @property
    def guided_sample(self):
        """``guided_sample(obs_history, reference, *, guidance_scale, guidance_steps=None, mask=None,
        generator=None, noise=None) -> GuidedSampleOutput``; absent (AttributeError) when the server
        does not offer it."""
        if "guided_sample" not in self.methods:
            raise AttributeError(f"the policy server {self.url} offers no guided_sample (methods "
                                 f"{list(self.methods)}): use a denoiser-free incorporator (select, "
                                 "override, average)")
        return self._guided_sample

    def _guided_sample(self, obs_history: torch.Tensor, reference: torch.Tensor, *, guidance_scale: float,
                       guidance_steps: int | None = None, mask: torch.Tensor | None = None,
                       generator: torch.Generator | None = None,
                       noise: torch.Tensor | None = None) -> GuidedSampleOutput:
        hist, ref = _np(obs_history), _np(reference)
        b, h, a = hist.shape[0], self.metadata.chunk_size, self.metadata.action_dim
        if ref.shape != (b, h, a):
            raise ValueError(f"`reference` must be ({b}, {h}, {a}), got {tuple(ref.shape)}")
        if guidance_scale < 0:
            raise ValueError(f"`guidance_scale` must be >= 0, got {guidance_scale}")
        req = {**self._obs(hist), wire.METHOD: "guided_sample", wire.REFERENCE: ref,
               wire.GUIDANCE_SCALE: float(guidance_scale),
               wire.GUIDANCE_STEPS: None if guidance_steps is None else int(guidance_steps)}
        if mask is not None:
            req[wire.MASK] = mask.detach().cpu().bool().numpy()
        if noise is not None:
            req[wire.NOISE] = _np(noise)
        reply = self._call(req, generator)
        dev = obs_history.device
        actions, max_abs = self._actions(reply, (b, h, a)), self._actions(reply, (b,), wire.MAX_ABS)
        actions[~torch.isfinite(max_abs)] = float("nan")  # no trustworthy magnitude: the nominal chunk runs
        return GuidedSampleOutput(actions=actions.to(dev), max_abs=max_abs.to(dev))

    def _sample_by_infer(self, hist: np.ndarray, k: int, generator: torch.Generator | None,
                         noise: torch.Tensor | None = None) -> torch.Tensor:
        """B x K plain infers. A server that takes ``eve/noise`` gets the initial noise drawn from the
        caller's generator as the in-process ``sample`` draws it (one (B, K, H, A) draw), so a
        deterministic sampler (flow Euler, DDIM) gives the in-process candidates; others get a seed each."""
        shape = (self.metadata.chunk_size, self.metadata.action_dim)
        if noise is None and generator is not None and wire.RNG_NOISE in self.rng:
            noise = torch.randn((hist.shape[0], k, *shape), generator=generator)
        if noise is not None and tuple(noise.shape) != (hist.shape[0], k, *shape):
            raise ValueError(f"`noise` must have shape {(hist.shape[0], k, *shape)}, got {tuple(noise.shape)}")
        rows = []
        for b in range(hist.shape[0]):
            for i in range(k):
                req = self._obs(hist[b:b + 1], batched=False)
                if noise is not None:
                    req[wire.NOISE] = _np(noise[b, i])
                elif generator is not None:
                    req[wire.SEED] = _draw_seed(generator)
                rows.append(self._actions(self._request(req), shape))
        return torch.stack(rows).reshape(hist.shape[0], k, *shape)

    # ------------------------------------------------------------------ transport
    def _call(self, req: dict, generator: torch.Generator | None) -> dict:
        """Adds the random state of ``generator`` to ``req``, sends it, advances ``generator`` to match."""
        if generator is not None and wire.RNG_GENERATOR_STATE in self.rng:
            req[wire.GENERATOR_STATE] = generator.get_state().numpy()
            reply = self._request(req)
            state = reply.get(wire.GENERATOR_STATE)
            if not isinstance(state, np.ndarray) or state.dtype != np.uint8:
                raise RemotePolicyError(f"{self.url} did not return {wire.GENERATOR_STATE!r}: the candidate "
                                        "stream would no longer be reproducible")
            generator.set_state(torch.from_numpy(np.array(state)))
            return reply
        if generator is not None:
            req[wire.SEED] = _draw_seed(generator)
        return self._request(req)

    def _actions(self, reply: dict, shape: tuple[int, ...], key: str = wire.ACTIONS) -> torch.Tensor:
        """The reply's ``key`` as a float32 tensor of ``shape``. A wrong shape or dtype is a counted
        fault (``stats["bad_replies"]``, one warning line) answered with NaN of that shape, so the
        stack's fallback rule acts (CandidateSampling: a finite candidate or the safe action;
        GuidedIncorporation: the nominal chunk), never a crash. Non-finite values are counted and passed on."""
        x = reply.get(key)
        problem = None
        if not isinstance(x, np.ndarray):
            problem = f"a {type(x).__name__}, not an array"
        elif tuple(x.shape) != tuple(shape):
            problem = f"shape {tuple(x.shape)}, expected {tuple(shape)}"
        elif x.dtype != np.float32:
            problem = f"dtype {x.dtype}, expected float32"
        elif not np.isfinite(x).all():
            self.stats["bad_replies"] += 1
            logger.warning("policy fault: %s replied %r with %d non-finite values; the stack's fallback acts",
                           self.url, key, int((~np.isfinite(x)).sum()))
            return torch.from_numpy(np.array(x))
        if problem is None:
            return torch.from_numpy(np.array(x))
        self.stats["bad_replies"] += 1
        logger.warning("policy fault: %s replied %r %s; the stack's fallback acts", self.url, key, problem)
        return torch.full(tuple(shape), float("nan"))

    def _request(self, req: dict) -> dict:
        data = wire.packb(req)
        self.stats["requests"] += 1

        def once():
            self._ws.send(data)
            return self._ws.recv(timeout=self.timeout_s)

        reply = self._with_retries(once, "waiting for a reply")
        if isinstance(reply, str):
            self.stats["server_errors"] += 1
            raise RemotePolicyError(f"{self.url} answered with an error: {reply[:2000]}")
        try:
            out = wire.unpackb(reply)
        except Exception as e:  # noqa: BLE001 - a garbled reply is the server's error
            raise RemotePolicyError(f"{self.url} sent an undecodable reply: {type(e).__name__}: {e}") from None
        if not isinstance(out, dict):
            raise RemotePolicyError(f"{self.url} replied with a {type(out).__name__}, not a map")
        self.last_server_timing = out.get(wire.SERVER_TIMING)
        return out

    def _with_retries(self, fn, what: str):
        """Runs ``fn`` on an open connection, reconnecting after a timeout or a drop, at most
        ``max_retries`` more times."""
        from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI  # noqa: PLC0415  optional extra: remote (websockets)

        with self._lock:
            attempt, errors = 0, []
            while True:
                stage = "connecting"
                try:
                    if self._ws is None:
                        self._connect()
                    stage = what
                    return fn()
                except InvalidURI as e:
                    raise RemotePolicyError(f"{self.url}: {e}") from None
                except TimeoutError:
                    connecting = stage == "connecting"
                    self.stats["connect_failures" if connecting else "timeouts"] += 1
                    err = f"timed out {stage} ({self.connect_timeout_s if connecting else self.timeout_s} s)"
                except ConnectionClosed as e:
                    self.stats["disconnects"] += 1
                    err = f"connection dropped {stage}: {e}"
                except (OSError, InvalidHandshake, EOFError) as e:
                    self.stats["connect_failures" if stage == "connecting" else "disconnects"] += 1
                    err = f"{type(e).__name__} {stage}: {e}"
                self._drop()
                errors.append(err)
                if attempt >= self.max_retries:
                    raise RemotePolicyError(f"{self.url}: {'; then '.join(errors)}; gave up after {attempt + 1} "
                                            f"attempts ({self.describe_stats()})")
                attempt += 1
                self.stats["retries"] += 1
                logger.warning("%s: %s; retry %d/%d", self.url, err, attempt, self.max_retries)
                time.sleep(self.backoff_s * 2 ** (attempt - 1))

    def _connect(self) -> None:
        from websockets.exceptions import InvalidStatus  # noqa: PLC0415  optional extra: remote (websockets)
        from websockets.sync.client import connect  # noqa: PLC0415  optional extra: remote (websockets)

        # no keepalive pings: every request has its own timeout, and a client or server busy in C code
        # for 20 s under load would otherwise drop a healthy connection ("keepalive ping timeout")
        headers = {"Authorization": f"Api-Key {self._token}"} if self._token else None
        try:
            # NOTE: legacy=True: a connection that outlives this call (websockets 17.1 deprecates a bare
            # connect() outside a with-block; closed by close())
            ws = connect(self.url, compression=None, max_size=None, open_timeout=self.connect_timeout_s,
                         close_timeout=1.0, ping_interval=None, additional_headers=headers, legacy=True)
        except InvalidStatus as e:
            code = e.response.status_code
            if code == 401:
                raise RemotePolicyError(f"{self.url} refused the connection (HTTP 401): send its token "
                                        f"(RemoteChunkPolicy(token=...) or {TOKEN_ENV})") from None
            raise
        try:
            first = ws.recv(timeout=self.connect_timeout_s)
        except BaseException:
            ws.close()
            raise
        try:
            meta = wire.unpackb(first) if isinstance(first, bytes) else None
        except Exception:  # noqa: BLE001 - a garbled first frame is "no metadata"
            meta = None
        if not isinstance(meta, dict):
            ws.close()
            raise RemotePolicyError(f"{self.url} sent no metadata map on connect (got {type(first).__name__})")
        sid = meta.get(wire.META_SERVER_ID)
        if self._server_id is not None or self.server_metadata:
            self.stats["reconnects"] += 1
            if sid != self._server_id:
                self.stats["server_restarts"] += 1
                logger.warning("%s: the policy server restarted (server id %s -> %s)", self.url, self._server_id, sid)
            if meta.get(wire.META_METADATA) != self.server_metadata.get(wire.META_METADATA):
                ws.close()
                raise RemotePolicyError(f"{self.url} now serves a different policy: {meta.get(wire.META_POLICY)!r} "
                                        f"with metadata {meta.get(wire.META_METADATA)}")
        self._ws, self._server_id, self.server_metadata = ws, sid, meta

    def _drop(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:  # noqa: BLE001 - the connection is gone either way
                pass
        self._ws = None

    # ------------------------------------------------------------------ bookkeeping
    def describe_stats(self) -> str:
        return ", ".join(f"{k} {v}" for k, v in self.stats.items())

    def close(self) -> None:
        """Closes the connection; logs the counters if anything went wrong."""
        with self._lock:
            self._drop()
        if any(v for k, v in self.stats.items() if k != "requests"):
            logger.warning("%s: %s", self.url, self.describe_stats())

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self._drop()
        except Exception:  # noqa: BLE001
            pass

    def __repr__(self) -> str:
        return f"RemoteChunkPolicy({self.url!r}, policy={self.server_metadata.get(wire.META_POLICY)!r})"


def _np(x) -> np.ndarray:
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    return a.astype(np.float32, copy=False) if a.dtype.kind == "f" else a


def _draw_seed(generator: torch.Generator) -> int:
    """A seed for one request, drawn from (and advancing) the caller's generator."""
    return int(torch.randint(0, 2**31 - 1, (1,), generator=generator))
