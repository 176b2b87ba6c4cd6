"""Remote policies on loopback: eve-serve-policy against openpi's published client and RemoteChunkPolicy,
a minimal plain-infer server, misbehaving servers, and evaluations whose policy server dies or restarts."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
import uuid
from pathlib import Path

import numpy as np
import pytest
import torch

from eve_gym.policies import wire
from eve_gym.policies.remote import RemoteChunkPolicy, RemotePolicyError
from eve_gym.testing import ScriptedPolicy
from eve_gym.testing.policy_servers import ScriptedServer, free_port, stop
from eve_gym.testing.policy_servers import start_server as _start_server
from tests.helpers import fake_stack

CHECKPOINT = "PickCube-v1-diffusion"
REPO = Path(__file__).resolve().parents[2]

# A policy server that dies (os._exit, no close frame) at its N-th policy call: a crash mid-episode.
DYING_SERVER = """
import os, sys, threading, torch
torch.set_num_threads(1)
from eve_gym.policies.factory import load_policy
from eve_gym.policies.serve import PolicyServer
name, port, die_at = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
inner = load_policy(name)
class Dying:
    metadata, checkpoint_dir, card, calls = inner.metadata, inner.checkpoint_dir, inner.card, 0
    def _tick(self):
        Dying.calls += 1
        if Dying.calls == die_at:
            os._exit(3)
    def sample(self, *a, **k):
        self._tick()
        return inner.sample(*a, **k)
    def guided_sample(self, *a, **k):
        self._tick()
        return inner.guided_sample(*a, **k)
server = PolicyServer(Dying(), name=name, port=port).start()
print(f"eve-serve-policy: serving {name} on {server.url}", flush=True)
threading.Event().wait()
"""


def start_server(cmd: list[str]) -> tuple[subprocess.Popen, str]:
    return _start_server(cmd, cwd=REPO)


def serve_cli(port: int = 0) -> tuple[subprocess.Popen, str]:
    return start_server([sys.executable, "-m", "eve_gym.cli.serve_policy", "--policy", CHECKPOINT,
                         "--port", str(port), "--torch-threads", "1"])


@pytest.fixture(scope="module")
def served():
    """``eve-serve-policy`` (the real CLI, in a subprocess) serving the shipped PickCube checkpoint."""
    proc, url = serve_cli()
    yield url
    stop(proc)


@pytest.fixture(scope="module")
def local():
    from eve_gym.policies.factory import load_policy

    return load_policy(CHECKPOINT)


SCRIPTED = ScriptedPolicy(chunk_size=4, n_action_steps=2)


def meta(methods=("infer", "sample", "guided_sample"), server_id: str | None = None) -> bytes:
    return wire.packb({wire.META_PROTOCOL: 1, wire.META_SERVER_ID: server_id or uuid.uuid4().hex,
                       wire.META_METADATA: dataclasses.asdict(SCRIPTED.metadata), wire.META_METHODS: list(methods),
                       wire.META_RNG: ["seed"]})


def plain_infer(req: dict) -> dict:
    """What a minimal server (e.g. pi0 behind openpi) implements: one chunk per call, its own noise."""
    g = torch.Generator().manual_seed(int(req.get(wire.SEED, 0)))
    hist = torch.from_numpy(np.array(req[wire.OBS_STATE], np.float32))[None]
    return {wire.ACTIONS: SCRIPTED.sample(hist, 1, generator=g)[0, 0].numpy()}


# ---------------------------------------------------------------------- openpi's client, unchanged
def test_openpi_client_gets_a_chunk_from_eve_serve_policy(served, local):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    host, port = served.removeprefix("ws://").split(":")
    client = WebsocketClientPolicy(host=host, port=int(port))
    server_meta = client.get_server_metadata()
    assert server_meta[wire.META_METADATA]["chunk_size"] == 16 and server_meta[wire.META_POLICY] == CHECKPOINT
    m = local.metadata
    hist = torch.randn(m.n_obs_steps, 42, generator=torch.Generator().manual_seed(5))
    out = client.infer({"observation/state": hist.numpy(), "eve/seed": 11})
    assert out["actions"].shape == (m.chunk_size, m.action_dim) and out["actions"].dtype == np.float32
    assert "infer_ms" in out["server_timing"]
    expected = local.sample(hist[None], 1, generator=torch.Generator().manual_seed(11))[0, 0]
    torch.testing.assert_close(torch.from_numpy(np.array(out["actions"])), expected, rtol=0, atol=0)
    # without a seed each call draws from the server's own stream: two chunks differ
    a, b = (client.infer({"observation/state": hist.numpy()})["actions"] for _ in range(2))
    assert not np.array_equal(a, b)
    with pytest.raises(RuntimeError, match="observation/state"):
        client.infer({"state": hist.numpy()})
    # the server keeps the connection after an error reply
    assert client.infer({"observation/state": hist.numpy()})["actions"].shape == (m.chunk_size, m.action_dim)


# ---------------------------------------------------------------------- RemoteChunkPolicy == in-process
def test_remote_candidates_and_guided_samples_equal_in_process(served, local):
    remote = RemoteChunkPolicy(served)
    try:
        assert remote.metadata == local.metadata
        shipped = json.loads((Path(local.checkpoint_dir) / "calibration.json").read_text())
        assert json.dumps(remote.calibration, sort_keys=True) == json.dumps(shipped, sort_keys=True)  # NaNs too
        hist = torch.randn(2, local.metadata.n_obs_steps, 42, generator=torch.Generator().manual_seed(0))
        g_local, g_remote = torch.Generator().manual_seed(123), torch.Generator().manual_seed(123)
        for _ in range(2):  # the second call checks that the generator came back advanced exactly
            torch.testing.assert_close(remote.sample(hist, 5, generator=g_remote),
                                       local.sample(hist, 5, generator=g_local), rtol=0, atol=0)
        assert torch.equal(g_remote.get_state(), g_local.get_state())
        m = local.metadata
        ref = torch.rand(2, m.chunk_size, m.action_dim, generator=torch.Generator().manual_seed(1)) - 0.5
        mask = torch.zeros(2, m.chunk_size, m.action_dim, dtype=torch.bool)
        mask[:, 1:9, :3] = True
        kw = dict(guidance_scale=2.0, guidance_steps=4, mask=mask)
        got = remote.guided_sample(hist, ref, generator=g_remote, **kw)
        want = local.guided_sample(hist, ref, generator=g_local, **kw)
        for name in ("actions", "max_abs"):
            torch.testing.assert_close(getattr(got, name), getattr(want, name), rtol=0, atol=0)
        assert not torch.equal(got.actions, local.guided_sample(hist, ref, generator=torch.Generator().manual_seed(9),
                                                                guidance_scale=0.0).actions)
        noise = torch.randn(1, 3, m.chunk_size, m.action_dim)
        torch.testing.assert_close(remote.sample(hist[:1], 3, noise=noise), local.sample(hist[:1], 3, noise=noise),
                                   rtol=0, atol=0)
        with pytest.raises(RemotePolicyError, match="obs_history"):  # the server's own check, as a clear error
            remote.sample(hist[:, :1], 2, generator=g_remote)
        assert remote.sample(hist, 1).shape == (2, 1, m.chunk_size, m.action_dim)  # still connected
        assert remote.stats["server_errors"] == 1 and remote.stats["retries"] == 0
    finally:
        remote.close()


def test_load_policy_returns_a_remote_policy_and_options_travel_in_the_url(served):
    from eve_gym.policies.factory import load_policy

    policy = load_policy(served + "?timeout_s=7&max_retries=1")
    try:
        assert isinstance(policy, RemoteChunkPolicy) and policy.url == served
        assert (policy.timeout_s, policy.max_retries) == (7.0, 1)
    finally:
        policy.close()
    with pytest.raises(ValueError, match="retries"):
        load_policy(served + "?retries=1")


# ---------------------------------------------------------------------- a server with plain infer only
def test_a_plain_infer_server_gives_candidates_by_k_calls_and_no_guided_sample():
    from eve_gym.wrappers import GuidedIncorporation

    calls = []

    async def handler(ws):
        await ws.send(meta(methods=("infer",)))
        async for msg in ws:
            req = wire.unpackb(msg)
            calls.append(req)
            await ws.send(wire.packb(plain_infer(req)))

    with ScriptedServer(handler) as server:
        policy = RemoteChunkPolicy(server.url)
        hist = torch.zeros(2, 1, 2)
        a = policy.sample(hist, 3, generator=torch.Generator().manual_seed(0))
        b = policy.sample(hist, 3, generator=torch.Generator().manual_seed(0))
        policy.close()
    assert a.shape == (2, 3, 4, 2) and len(calls) == 12  # B x K plain calls per sample
    assert all(wire.METHOD not in c and c[wire.OBS_STATE].shape == (1, 2) for c in calls)
    torch.testing.assert_close(a, b, rtol=0, atol=0)  # seeds drawn from the generator: reproducible
    assert len({tuple(x.reshape(-1).tolist()) for x in a.reshape(6, -1)}) == 6  # K different candidates
    assert getattr(policy, "guided_sample", None) is None
    env = fake_stack(policy, chunk_size=4, n_action_steps=2, num_candidates=3)
    with pytest.raises(TypeError, match="use 'average', 'override' or 'select'"):
        GuidedIncorporation(env, policy, method="guided")


# ---------------------------------------------------------------------- failures: counted, bounded
def test_a_silent_server_times_out_with_bounded_retries_and_counts():
    sid = uuid.uuid4().hex

    async def silent(ws):
        await ws.send(meta(server_id=sid))
        async for _ in ws:
            pass  # never answers

    with ScriptedServer(silent) as server:
        policy = RemoteChunkPolicy(server.url, timeout_s=0.3, max_retries=2, backoff_s=0.0)
        with pytest.raises(RemotePolicyError, match=r"timed out waiting for a reply .*gave up after 3 attempts"):
            policy.sample(torch.zeros(1, 1, 2), 2, generator=torch.Generator().manual_seed(0))
        assert policy.stats["timeouts"] == 3 and policy.stats["retries"] == 2 and policy.stats["reconnects"] == 2
        assert policy.stats["server_restarts"] == 0
        policy.close()


def test_a_dropped_connection_and_a_restarted_server_are_retried_counted_and_reproducible():
    state = {"connections": 0, "server_id": uuid.uuid4().hex}

    async def flaky(ws):
        state["connections"] += 1
        n = state["connections"]
        if n == 3:
            state["server_id"] = uuid.uuid4().hex  # from the third connection on: "restarted"
        await ws.send(meta(methods=("infer",), server_id=state["server_id"]))
        async for msg in ws:
            if n in (1, 2):  # drop the first two connections at their first request
                ws.transport.abort()  # no close frame: as if the process died
                return
            await ws.send(wire.packb(plain_infer(wire.unpackb(msg))))

    with ScriptedServer(flaky) as server:
        policy = RemoteChunkPolicy(server.url, timeout_s=5, max_retries=3, backoff_s=0.01)
        a = policy.sample(torch.zeros(1, 1, 2), 1, generator=torch.Generator().manual_seed(4))
        s = dict(policy.stats)
        policy.close()
    assert s["disconnects"] == 2 and s["retries"] == 2 and s["reconnects"] == 2 and s["server_restarts"] == 1
    want = SCRIPTED.sample(torch.zeros(1, 1, 2), 1, generator=torch.Generator().manual_seed(
        int(torch.randint(0, 2**31 - 1, (1,), generator=torch.Generator().manual_seed(4)))))
    torch.testing.assert_close(a, want, rtol=0, atol=0)


def test_an_unreachable_server_fails_at_construction_with_a_clear_error():
    port = free_port()
    with pytest.raises(RemotePolicyError, match=rf"127.0.0.1:{port}.*Connection ?Refused.*gave up after 2 attempts"):
        RemoteChunkPolicy(f"ws://127.0.0.1:{port}", max_retries=1, backoff_s=0.0, connect_timeout_s=2)


def test_a_server_that_sends_no_eve_metadata_needs_it_named():
    async def openpi_like(ws):
        await ws.send(wire.packb({}))  # openpi's server with an empty metadata map
        async for _ in ws:
            pass

    with ScriptedServer(openpi_like) as server:
        with pytest.raises(RemotePolicyError, match="eve/metadata"):
            RemoteChunkPolicy(server.url, connect_timeout_s=2)
        policy = RemoteChunkPolicy(server.url, metadata=SCRIPTED.metadata)
        assert policy.methods == ("infer",) and getattr(policy, "guided_sample", None) is None
        policy.close()


# ---------------------------------------------------------------------- evaluations over the wire
def _records(out: Path) -> list[dict]:
    recs = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    return sorted(recs, key=lambda r: (r["arm"], r["episode_id"]))


def _comparable(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if k not in ("latency", "wall_s")}


@pytest.mark.timeout(1120)  # above its subprocesses' own timeouts (900 + 120 s)
@pytest.mark.sim
@pytest.mark.slow
def test_eve_eval_against_a_server_that_restarts_mid_episode_equals_in_process(tmp_path):
    def eve_eval(out: str, *policy: str) -> subprocess.CompletedProcess:
        proc = subprocess.run([sys.executable, "-m", "eve_gym.cli.eval", "--preset", "smoke", "--arms", "always",
                               "--episodes", "1", *policy, "--out", str(tmp_path / out)],
                              capture_output=True, text=True, timeout=900, stdin=subprocess.DEVNULL, cwd=REPO)
        assert proc.returncode == 0, proc.stderr[-3000:]
        return proc

    eve_eval("local")
    port = free_port()
    dying, _ = start_server([sys.executable, "-c", DYING_SERVER, CHECKPOINT, str(port), "6"])
    restarted = {}

    def restart() -> None:  # a supervisor: when the server dies, start it again on the same port
        dying.wait()
        restarted["proc"], _ = serve_cli(port)

    watcher = threading.Thread(target=restart, daemon=True)
    watcher.start()
    try:
        proc = eve_eval("remote", "--policy", f"ws://127.0.0.1:{port}?max_retries=9&backoff_s=0.25")
        assert dying.returncode == 3, "the first server did not die mid-episode"
        assert "the policy server restarted" in proc.stderr
        local, remote = _records(tmp_path / "local"), _records(tmp_path / "remote")
        assert remote[0]["error"] is None and remote[0]["interventions"] > 0
        assert [_comparable(r) for r in remote] == [_comparable(r) for r in local]
    finally:
        stop(dying)
        watcher.join(timeout=120)
        if "proc" in restarted:
            stop(restarted["proc"])


@pytest.mark.sim
@pytest.mark.slow
def test_a_server_killed_mid_episode_is_an_error_record_and_the_run_goes_on(tmp_path):
    from eve_gym.eval.evaluate import run_eval
    from eve_gym.eval.presets import ARMS, get_preset

    port = free_port()
    dying, _ = start_server([sys.executable, "-c", DYING_SERVER, CHECKPOINT, str(port), "4"])
    try:
        url = f"ws://127.0.0.1:{port}?max_retries=1&backoff_s=0.1&connect_timeout_s=2"
        cfg = dataclasses.replace(get_preset("smoke"), arms=(ARMS["always"],), episodes=2, policy=url,
                                  out=str(tmp_path / "run"))
        summary = run_eval(cfg, argv=["test"], progress=False)
    finally:
        stop(dying)
    assert dying.returncode == 3
    first, second = _records(tmp_path / "run")
    assert "RemotePolicyError" in first["error"] and "connection dropped" in first["error"]
    assert "disconnects 1" in first["error"]
    assert second["error"] and "RemotePolicyError" in second["error"]  # no server: the next build fails too
    assert (tmp_path / "run" / "summary.json").is_file() and summary is not None

