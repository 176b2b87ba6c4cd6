"""Fault injection: >= 1000 verifier calls through a loopback server mixing every fault kind, all counted."""
from __future__ import annotations

import asyncio
import collections
import logging
import socket
import threading

import numpy as np
import pytest

from eve_gym.testing import ScriptedVLMServer
from eve_gym.verifiers.base import VerifierOutput
from eve_gym.verifiers.client import FAULT_KINDS, VLMClient, fault_kind
from eve_gym.verifiers.pivot import PivotVerifier

pytestmark = pytest.mark.vlm

ROUNDS = 90
#: scripted behaviour -> the fault kind it must be counted as (None = an answer, not a fault)
EXPECTED = {"valid": None, "fenced": None, "trailing_comma": None, "malformed": "malformed",
            "invalid_choice": "invalid_choice", "http500": "http_5xx", "http400": "http_4xx", "hang": "timeout",
            "empty": "empty", "oversized": "oversized", "not_a_completion": "bad_response"}
MAX_REPLY = 2000


class _JunkServer:
    """A loopback server whose 200 replies are JSON but not chat completions."""

    def __enter__(self):
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *a):
                pass

            def do_POST(self):  # noqa: N802
                self.rfile.read(int(self.headers.get("Content-Length", 0)))
                data = b'{"not": "a completion"}'
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        class Server(ThreadingHTTPServer):
            request_queue_size = 256  # NOTE: the default backlog of 5 refuses bursts of connects
            daemon_threads = True

        self.httpd = Server(("127.0.0.1", 0), Handler)
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()
        self.base_url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


class _SilentServer:
    """A loopback server that accepts connections and never answers: every call to it is a timeout by construction."""

    def __enter__(self):
        self.sock = socket.create_server(("127.0.0.1", 0), backlog=256)
        self.held: list[socket.socket] = []
        self.stop = threading.Event()

        def hold():
            self.sock.settimeout(0.1)
            while not self.stop.is_set():
                try:
                    conn, _ = self.sock.accept()
                except (TimeoutError, OSError):
                    continue
                self.held.append(conn)  # never read, never answered, closed at exit

        self.thread = threading.Thread(target=hold, daemon=True)
        self.thread.start()
        self.base_url = f"http://127.0.0.1:{self.sock.getsockname()[1]}/v1"
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()
        for conn in self.held:
            conn.close()
        self.sock.close()


def _dead_url() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}/v1"  # closed again: connections are refused


def test_every_fault_kind_becomes_a_counted_logged_abstention(make_input, caplog, monkeypatch):
    import eve_gym.verifiers.pivot as pivot

    # draw the overlay once: the faults are under test, not the drawing (which would block the event loop)
    real, cache = pivot.render_pivot_image, []

    def render_once(*a, **k):
        if not cache:
            cache.append(real(*a, **k))
        return cache[0]

    monkeypatch.setattr(pivot, "render_pivot_image", render_once)
    served: collections.Counter = collections.Counter()
    lock = threading.Lock()

    def scripted(name, text):
        def reply(request):
            with lock:
                served[name] += 1
            return text
        return reply

    # NOTE: every fault is one by construction, whatever the machine's load: timeouts come from a server that
    # never answers (a short client timeout), and the scripted server's client has a timeout no answer can miss
    script = [b for b in EXPECTED if b not in ("empty", "oversized", "not_a_completion", "hang")]
    script += [scripted("empty", ""), scripted("oversized", "x" * (MAX_REPLY + 1))]
    inp = make_input()

    def verifier(url, timeout_s):
        client = VLMClient([url], "scripted-vlm", image_size=56, timeout_s=timeout_s, max_retries=0,
                           max_concurrency=16, max_reply_chars=MAX_REPLY)
        return PivotVerifier(client, num_paths=3)

    with ScriptedVLMServer(replies=script, cycle=True) as server, _JunkServer() as junk, _SilentServer() as silent:
        main, dead, bad = verifier(server.base_url, 300.0), verifier(_dead_url(), 300.0), verifier(junk.base_url, 300.0)
        hung = verifier(silent.base_url, 0.5)

        async def run():
            calls = [main.averify(inp) for _ in range(ROUNDS * len(script))]
            calls += [dead.averify(inp) for _ in range(ROUNDS)] + [bad.averify(inp) for _ in range(ROUNDS)]
            calls += [hung.averify(inp) for _ in range(ROUNDS)]
            try:
                return await asyncio.gather(*calls)
            finally:
                for v in (main, dead, bad, hung):
                    await v.client.aclose()

        with caplog.at_level(logging.WARNING, logger="eve_gym.verifiers"):
            outputs = asyncio.run(run())

    assert len(outputs) >= 1000 and all(isinstance(o, VerifierOutput) for o in outputs)
    # request i got script[i % len(script)] (cycle=True); the behaviour is known from the arrival index
    names = [b if isinstance(b, str) else ("empty", "oversized")[j - len(script) + 2] for j, b in enumerate(script)]
    n_posts = sum(1 for r in server.requests if r["method"] == "POST")
    assert n_posts == ROUNDS * len(script)  # every request reached the scripted server and was answered
    by_behaviour = collections.Counter(names[i % len(names)] for i in range(n_posts))
    assert by_behaviour["empty"] == served["empty"] and by_behaviour["oversized"] == served["oversized"]
    expected = collections.Counter({EXPECTED[b]: n for b, n in by_behaviour.items() if EXPECTED[b] is not None})
    expected["timeout"] = ROUNDS
    expected["connection"] = ROUNDS
    expected["bad_response"] = ROUNDS
    counted = collections.Counter(k for k in map(fault_kind, outputs) if k is not None)
    assert counted == expected, (counted, expected)
    assert set(counted) == set(FAULT_KINDS) - {"error"}  # every kind but the catch-all was injected
    answered = sum(1 for o in outputs if not o.abstained)
    assert answered == sum(n for b, n in by_behaviour.items() if b in EXPECTED and EXPECTED[b] is None)
    # each fault was logged as an abstention with its reason
    assert caplog.text.count("abstains (") >= sum(expected.values())


def test_fault_kind_of_every_status():
    out = lambda status, error=None: VerifierOutput("pivot", None, parse_status=status, error=error)  # noqa: E731
    assert fault_kind(out("error", "timeout: no reply within 1 s")) == "timeout"
    assert fault_kind(out("error", "timed out after 5 s")) == "timeout"
    assert fault_kind(out("error", "connection: ConnectError")) == "connection"
    assert fault_kind(out("error", "http: HTTP 502 from u: bad gateway")) == "http_5xx"
    assert fault_kind(out("error", "http: HTTP 404 from u: no route")) == "http_4xx"
    assert fault_kind(out("error", "empty: the reply has no content")) == "empty"
    assert fault_kind(out("error", "no candidates")) == "error"
    assert fault_kind(out("failed", "no JSON object in the reply")) == "malformed"
    assert fault_kind(out("failed", "invalid action {'move': 7}")) == "invalid_choice"
    assert fault_kind(out("abstain")) is None and fault_kind(out("ok")) is None
    assert fault_kind(VerifierOutput("pivot", np.zeros((2, 2), np.float32), choice=0)) is None


def test_fault_counts_reach_the_records_and_summary():
    from eve_gym.reporting.report import summarize
    from eve_gym.runs import make_record

    recs = [make_record(arm="eve", task="T", episode_id=i, seed=i, faults={"timeout": 2, "empty": i})
            for i in range(3)] + [make_record(arm="base", task="T", episode_id=0, seed=0)]
    s = summarize(recs)
    assert s["per_task"]["T"]["eve"]["faults"] == {"empty": 3, "timeout": 6}
    assert s["faults"] == {"empty": 3, "timeout": 6}
    with pytest.raises(ValueError, match="faults"):
        make_record(arm="eve", task="T", episode_id=0, seed=0, faults={"timeout": -1})


def test_the_eval_fault_counter_counts_what_the_ensemble_audits():
    from eve_gym.eval.worker import _FaultCounter

    seen = []

    class Audit:
        def record(self, output, meta=None):
            seen.append(output)

    counter = _FaultCounter(Audit())
    for err in ("timeout: x", "http: HTTP 500 from u: y", "timeout: z"):
        counter.record(VerifierOutput("pivot", None, parse_status="error", error=err), {})
    counter.record(VerifierOutput("pivot", None, parse_status="abstain"), {})
    assert counter.counts == {"timeout": 2, "http_5xx": 1} and len(seen) == 4
