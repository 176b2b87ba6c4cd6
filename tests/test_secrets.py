"""The VLM API key comes from EVE_VLM_API_KEY and appears in no log, manifest, record, audit file or error."""
from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from eve_gym.testing import ScriptedVLMServer
from eve_gym.verifiers.client import VLMClient, VLMRequestError

KEY = "sk-planted-3f9a1c77e0b4-do-not-leak"


def _grep_tree(root: Path) -> list[str]:
    return [str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and KEY.encode() in p.read_bytes()]


@pytest.mark.vlm
def test_a_server_that_echoes_the_key_in_an_error_does_not_leak_it(monkeypatch):
    monkeypatch.setenv("EVE_VLM_API_KEY", KEY)

    class Echo(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, *a):
            pass

        def do_POST(self):  # noqa: N802
            self.rfile.read(int(self.headers.get("Content-Length", 0)))
            data = json.dumps({"error": f"bad request, headers: {dict(self.headers)}"}).encode()
            self.send_response(500)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Echo)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        client = VLMClient([f"http://127.0.0.1:{httpd.server_address[1]}/v1"], "m", image_size=56, max_retries=0)

        async def ask():
            async with client:
                return await client.achat("hi", [np.zeros((56, 56, 3), np.uint8)])

        with pytest.raises(VLMRequestError) as exc:
            asyncio.run(ask())
    finally:
        httpd.shutdown()
        httpd.server_close()
    assert "Authorization" in str(exc.value) or "authorization" in str(exc.value)
    assert KEY not in str(exc.value) and "[REDACTED]" in str(exc.value)
    assert KEY not in repr(client) and KEY not in json.dumps(vars(client), default=str)


@pytest.mark.timeout(1900)  # above its subprocesses' own timeouts (1200 + 600 s)
@pytest.mark.sim
@pytest.mark.vlm
@pytest.mark.slow
def test_a_planted_key_is_in_no_output_of_a_vlm_evaluation(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "EVE_VLM_API_KEY": KEY}
    with ScriptedVLMServer(replies="valid", api_key=KEY, model="scripted-vlm") as server:
        proc = subprocess.run([sys.executable, "-m", "eve_gym.cli.eval", "--preset", "smoke", "--episodes", "1",
                               "--verifiers", "vlm", "--vlm-base-url", server.base_url, "--vlm-model", "scripted-vlm",
                               "--out", str(out)], env=env, capture_output=True, text=True, timeout=1200,
                              stdin=subprocess.DEVNULL)
        posts = [r for r in server.requests if r["method"] == "POST"]
        assert posts and all(r["headers"]["authorization"] == f"Bearer {KEY}" for r in posts)  # it was used
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert list((out / "verifier_calls").rglob("*.jsonl")), "no audit file was written"
    assert KEY not in proc.stdout and KEY not in proc.stderr
    assert _grep_tree(out) == []
    # and the wrong key is a one-line error before any env, without the key in it
    bad = subprocess.run([sys.executable, "-m", "eve_gym.cli.eval", "--preset", "smoke", "--episodes", "1",
                          "--verifiers", "vlm", "--vlm-base-url", "http://127.0.0.1:9/v1",
                          "--out", str(tmp_path / "b")],
                         env=env, capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)
    assert bad.returncode == 2 and KEY not in bad.stderr + bad.stdout
