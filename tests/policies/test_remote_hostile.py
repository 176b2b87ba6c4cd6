"""Hostile clients of eve-serve-policy on loopback: malformed, truncated and oversized frames, wrong dtypes
and shapes, unknown methods, 32 clients at once, a client that never speaks; the token off loopback."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
from websockets.sync.client import connect

from eve_gym.policies import wire
from eve_gym.policies.remote import RemoteChunkPolicy, RemotePolicyError
from eve_gym.policies.serve import MAX_NUM_SAMPLES, PolicyServer
from eve_gym.testing import ScriptedPolicy

REPO = Path(__file__).resolve().parents[2]
SCRIPTED = ScriptedPolicy(chunk_size=4, n_action_steps=2)
GOOD = {wire.OBS_STATE: np.zeros((1, 1, 2), np.float32), wire.METHOD: "sample", wire.NUM_SAMPLES: 2}


class Exploding(ScriptedPolicy):
    """A policy whose sampling fails inside (a bug): the reply must not carry the traceback."""

    def sample(self, obs_history, num_samples, *, generator=None, noise=None):
        raise RuntimeError("boom\nTraceback (most recent call last):\n  secret internals")


@pytest.fixture()
def server():
    with PolicyServer(SCRIPTED, max_frame_bytes=64 * 1024, max_connections=40) as s:
        yield s


def ask(ws, frame) -> bytes | str:
    ws.send(frame)
    return ws.recv(timeout=10)


def is_good(reply) -> bool:
    return isinstance(reply, bytes) and wire.unpackb(reply)[wire.ACTIONS].shape == (1, 2, 4, 2)


def raw_array(data: bytes, dtype: str, shape) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


@pytest.mark.parametrize(
    "frame, match",
    [
        (b"\xc1\xc1\xc1", "undecodable msgpack request"),  # malformed msgpack
        (wire.packb(GOOD)[:-7], "undecodable msgpack request"),  # truncated
        ("a text frame", "requests must be binary"),
        (wire.packb([1, 2, 3]), "a request must be a msgpack map"),
        (wire.packb({**GOOD, wire.METHOD: "delete_all"}), "'eve/method' must be absent, 'sample' or"),
        (wire.packb({**GOOD, wire.OBS_STATE: np.zeros((1, 2), np.float32)}), "'observation/state' must have 3 dims"),
        (wire.packb({**GOOD, wire.OBS_STATE: "zeros"}), "'observation/state' must be a numpy array"),
        (wire.packb({**GOOD, wire.OBS_STATE: np.zeros((1, 1, 2), bool)}), "must be a float array"),
        (wire.packb({**GOOD, wire.NUM_SAMPLES: -3}), "'eve/num_samples' must be an int >= 1"),
        (wire.packb({**GOOD, wire.NUM_SAMPLES: MAX_NUM_SAMPLES + 1}), f"must be <= {MAX_NUM_SAMPLES}"),
        (wire.packb({**GOOD, wire.GENERATOR_STATE: np.zeros(3, np.uint8)}), "not a torch CPU generator state"),
        (msgpack.packb({"observation/state": raw_array(b"\0" * 8, "|O", [1])}), "undecodable msgpack request"),
        (msgpack.packb({"observation/state": raw_array(b"\0" * 8, "<f4", [10**6, 10**6])}), "undecodable"),
    ],
)
def test_a_bad_frame_gets_one_error_line_and_the_connection_keeps_serving(server, frame, match):
    with connect(server.url, max_size=None) as ws:
        ws.recv(timeout=10)  # metadata
        reply = ask(ws, frame)
        assert isinstance(reply, str) and match in reply and "\n" not in reply and "Traceback" not in reply
        assert is_good(ask(ws, wire.packb(GOOD)))


def test_a_failing_policy_sends_no_traceback():
    with PolicyServer(Exploding(chunk_size=4, n_action_steps=2)) as s, connect(s.url) as ws:
        ws.recv(timeout=10)
        reply = ask(ws, wire.packb(GOOD))
    assert reply == "eve-serve-policy: RuntimeError: boom"


def test_an_oversized_frame_closes_only_that_connection(server):
    from websockets.exceptions import ConnectionClosed

    big = wire.packb({**GOOD, wire.OBS_STATE: np.zeros((1, 1, 40_000), np.float32)})  # 160 KB > 64 KiB
    with connect(server.url, max_size=None) as ws, connect(server.url) as other:
        ws.recv(timeout=10), other.recv(timeout=10)
        ws.send(big)
        with pytest.raises(ConnectionClosed) as e:
            ws.recv(timeout=10)
        assert e.value.rcvd.code == 1009 and "exceeds limit of 65536 bytes" in e.value.rcvd.reason
        assert is_good(ask(other, wire.packb(GOOD)))


def test_32_clients_at_once_and_one_that_never_speaks_are_all_served(server):
    mute = connect(server.url)  # connects, reads nothing, sends nothing
    hist = torch.randn(1, 1, 2, generator=torch.Generator().manual_seed(0))
    want = SCRIPTED.sample(hist, 3, generator=torch.Generator().manual_seed(1))
    results, errors = [], []

    def client() -> None:
        try:
            policy = RemoteChunkPolicy(server.url, timeout_s=60)
            results.append(policy.sample(hist, 3, generator=torch.Generator().manual_seed(1)))
            policy.close()
        except Exception as e:  # noqa: BLE001 - collected for the assertion
            errors.append(e)

    threads = [threading.Thread(target=client) for _ in range(32)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    mute.close()
    assert not errors and len(results) == 32
    assert all(torch.equal(r, want) for r in results)


def test_past_max_connections_a_client_is_refused_not_queued():
    with PolicyServer(SCRIPTED, max_connections=1) as s:
        first = RemoteChunkPolicy(s.url)
        with pytest.raises(RemotePolicyError, match="503"):
            RemoteChunkPolicy(s.url, max_retries=0, connect_timeout_s=5)
        assert first.sample(torch.zeros(1, 1, 2), 1).shape == (1, 1, 4, 2)
        first.close()


def test_a_token_is_required_off_loopback_and_checked_in_openpis_header(monkeypatch):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    from websockets.exceptions import InvalidStatus

    with pytest.raises(ValueError, match=r"'0.0.0.0' \(not loopback\) needs a token"):
        PolicyServer(SCRIPTED, host="0.0.0.0")
    proc = subprocess.run(
        [sys.executable, "-m", "eve_gym.cli.serve_policy", "--policy", "PickCube-v1-diffusion", "--host", "0.0.0.0"],
        capture_output=True, text=True, timeout=120, cwd=REPO, stdin=subprocess.DEVNULL,
        env={k: v for k, v in os.environ.items() if k != "EVE_POLICY_TOKEN"},
    )  # fmt: skip
    assert proc.returncode != 0 and "is not loopback: pass --token" in proc.stderr
    monkeypatch.delenv("EVE_POLICY_TOKEN", raising=False)
    with PolicyServer(SCRIPTED, token="s3cret") as s:  # a token on loopback too (tests bind nothing else)
        with pytest.raises(RemotePolicyError, match="HTTP 401.*send its token"):
            RemoteChunkPolicy(s.url)
        with pytest.raises(RemotePolicyError, match="HTTP 401"):
            RemoteChunkPolicy(s.url, token="wrong")
        policy = RemoteChunkPolicy(s.url, token="s3cret")
        assert policy.sample(torch.zeros(1, 1, 2), 1).shape == (1, 1, 4, 2)
        policy.close()
        monkeypatch.setenv("EVE_POLICY_TOKEN", "s3cret")
        RemoteChunkPolicy(s.url).close()
        host, port = s.url.removeprefix("ws://").split(":")
        client = WebsocketClientPolicy(host=host, port=int(port), api_key="s3cret")
        assert client.infer({wire.OBS_STATE: np.zeros((1, 2), np.float32)})["actions"].shape == (4, 2)
        with pytest.raises(InvalidStatus):
            WebsocketClientPolicy(host=host, port=int(port))
