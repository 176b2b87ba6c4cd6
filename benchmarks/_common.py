"""Shared pieces of the benchmarks: the machine line, a loopback VLM server of fixed latency and
concurrency, the steered stack on a real PickCube-v1 env, peak memory, and JSON output."""
from __future__ import annotations

import asyncio
import json
import os
import platform
import resource
import statistics
import threading
import time
from pathlib import Path
from typing import Any

from eve_gym.testing.vlm_server import DEFAULT_PAYLOAD, payload_from_schema

__all__ = ["LimitedVLMServer", "build_stack", "machine", "median", "peak_rss_mb", "rss_mb", "servers_in_subprocess",
           "write_json"]


def machine() -> dict[str, Any]:
    """The machine a figure was measured on (the benchmarks print it beside every figure)."""
    import torch

    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model or platform.processor(), "nproc": os.cpu_count(), "machine": platform.machine(),
            "python": platform.python_version(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "load_avg_1min": round(os.getloadavg()[0], 2)}


def median(xs) -> float:
    return float(statistics.median(list(xs)))


def rss_mb() -> float:
    """Resident memory of this process now, MB (from /proc)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def comparable_records(out: str | Path) -> dict:
    """A run's records by key, without their timings, as canonical JSON (so that an error record's NaNs compare
    equal): two runs gave the same records when these are equal."""
    from eve_gym.runs import read_records, record_key, without_timings

    return {record_key(r): json.dumps(without_timings(r), sort_keys=True) for r in read_records(out)}


def write_json(path: str | None, data: dict[str, Any]) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(data, indent=1, default=float) + "\n")


class LimitedVLMServer:
    """A loopback OpenAI-compatible chat server that answers after ``latency_s`` with at most
    ``concurrency`` requests in service at once (later ones queue), like a VLM server with a fixed
    batch room. asyncio in a daemon thread, so that serving costs little next to what is measured.

    Replies are valid JSON for the request's ``response_format`` schema (the scripted server's
    "valid"). ``answer_times`` holds completion times (perf_counter), ``max_in_flight`` the most
    requests received and not yet answered at once.
    """

    def __init__(self, *, latency_s: float, concurrency: int, model: str = "bench") -> None:
        if concurrency < 1:
            raise ValueError(f"`concurrency` must be >= 1, got {concurrency}")
        self.latency_s, self.concurrency, self.model = latency_s, concurrency, model
        self.answer_times: list[float] = []
        self.max_in_flight = self._in_flight = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._port: int | None = None

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self._port}/v1"

    def start(self) -> LimitedVLMServer:
        ready = threading.Event()

        def serve() -> None:
            loop = self._loop = asyncio.new_event_loop()
            sem = asyncio.Semaphore(self.concurrency)
            server = loop.run_until_complete(asyncio.start_server(
                lambda r, w: self._handle(r, w, sem), "127.0.0.1", 0, backlog=1024))
            self._port = server.sockets[0].getsockname()[1]
            ready.set()
            loop.run_forever()
            server.close()
            loop.run_until_complete(server.wait_closed())
            loop.close()

        self._thread = threading.Thread(target=serve, daemon=True, name="LimitedVLMServer")
        self._thread.start()
        ready.wait(30)
        return self

    def close(self) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> LimitedVLMServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def answered_between(self, t0: float, t1: float) -> int:
        return sum(t0 <= t < t1 for t in list(self.answer_times))

    def _content(self, request: dict[str, Any]) -> str:
        schema = ((request.get("response_format") or {}).get("json_schema") or {}).get("schema")
        return json.dumps(payload_from_schema(schema) if schema else dict(DEFAULT_PAYLOAD))

    async def _handle(self, reader, writer, sem) -> None:
        try:
            line = await reader.readline()
            headers = {}
            while True:
                h = await reader.readline()
                if h in (b"\r\n", b"\n", b""):
                    break
                k, _, v = h.decode("latin-1").partition(":")
                headers[k.strip().lower()] = v.strip()
            body = await reader.readexactly(int(headers.get("content-length", 0) or 0))
            self._in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self._in_flight)
            try:
                async with sem:
                    await asyncio.sleep(self.latency_s)
            finally:
                self._in_flight -= 1
            if line.split(b" ")[:1] != [b"POST"]:
                out, status = {"object": "list", "data": [{"id": self.model, "object": "model"}]}, "200 OK"
            else:
                request = json.loads(body or b"{}")
                out, status = {"id": "bench", "object": "chat.completion", "model": self.model, "choices": [
                    {"index": 0, "message": {"role": "assistant", "content": self._content(request)},
                     "finish_reason": "stop"}]}, "200 OK"
            data = json.dumps(out).encode()
            writer.write(f"HTTP/1.1 {status}\r\nContent-Type: application/json\r\nContent-Length: {len(data)}\r\n"
                         "Connection: close\r\n\r\n".encode() + data)
            await writer.drain()
            self.answer_times.append(time.perf_counter())
        except (ConnectionError, asyncio.IncompleteReadError, ValueError):
            pass
        finally:
            writer.close()


def build_stack(*, verifiers: str = "ensemble", base_urls: list[str] | None = None, num_candidates: int = 40,
                policy=None, task_name: str = "PickCube-v1", max_concurrency: int = 8, seed: int = 0,
                sensor_size: int = 256):
    """The steered stack of ``eve-eval`` (verify at every replan: the ``always`` arm, with the VLM backend on
    ``base_urls``) on a real env, built by :func:`eve_gym.eval.build.build`, or the monitored base arm
    (``verifiers="none"``); ``verifiers`` is "ensemble", "pivot", "primitive" or "none".

    Returns ``(env, policy, task)``.
    """
    import dataclasses

    from eve_gym.eval.build import build_arm, configure
    from eve_gym.eval.config import VerifierBackendConfig
    from eve_gym.eval.presets import ARMS

    kinds = {"ensemble": ("pivot", "primitive"), "pivot": ("pivot",), "primitive": ("primitive",),
             "none": ()}[verifiers]
    weights = dict(zip(kinds, (0.3, 0.7) if len(kinds) == 2 else (1.0,)))
    arm = dataclasses.replace(ARMS["always"], name=f"bench_{verifiers}", verifiers=kinds,
                              **({"weights": weights} if weights else {}))
    backend = VerifierBackendConfig(backend="vlm", **({"vlm_base_url": tuple(base_urls)} if base_urls else {}),
                                    vlm_model="bench", vlm_timeout_s=120, vlm_max_concurrency=max_concurrency,
                                    image_size=448, sensor_size=sensor_size)
    # NOTE: configure + build_arm, not build: build's preflight would ask the server's /models, one more answer
    # in the throughput windows
    arm, cfg = configure(task_name, arm, None, backend, num_candidates=num_candidates, seed=seed, stac_threshold=0.0,
                         guidance_scale=2.0, guidance_steps=6)
    built = build_arm(task_name, arm, cfg, policy=policy)
    return built.env, built.policy, built.task


def _serve(n: int, latency_s: float, concurrency: int, urls, stop) -> None:
    servers = [LimitedVLMServer(latency_s=latency_s, concurrency=concurrency).start() for _ in range(n)]
    urls.put([sv.base_url for sv in servers])
    stop.wait()
    for sv in servers:
        sv.close()


class servers_in_subprocess:  # noqa: N801 - used like a function: ``with servers_in_subprocess(...) as urls``
    """``n`` LimitedVLMServers in a child process (so that serving does not share this process's GIL
    and cores' time with the client being measured); yields their base URLs."""

    def __init__(self, n: int, *, latency_s: float, concurrency: int) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._urls, self._stop = ctx.Queue(), ctx.Event()
        self._proc = ctx.Process(target=_serve, args=(n, latency_s, concurrency, self._urls, self._stop),
                                 daemon=True)

    def __enter__(self) -> list[str]:
        self._proc.start()
        return self._urls.get(timeout=120)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.terminate()
