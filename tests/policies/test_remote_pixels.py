"""The shipped pixel policy steered over the wire on named fields (camera image uint8, proprioception,
prompt): eve-serve-policy and eve-eval on loopback give the in-process records, also through a server
killed and restarted mid-run, and with plain ``infer`` only; openpi's own client sends it images."""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from eve_gym.policies import wire
from eve_gym.testing.policy_servers import free_port, start_server, stop

PIXEL = "PutCubeOnPlate-v1-pixel-flow"
TASK = "PutCubeOnPlatePixels-v1@light0.5"
REPO = Path(__file__).resolve().parents[2]
STEPS = 16  # two replans: cheap, and the steered arm intervenes at both

# The pixel policy served until its N-th policy call, then the process dies (os._exit, no close frame).
DYING_SERVER = """
import os, sys, threading, torch
torch.set_num_threads(1)
from eve_gym.policies.factory import load_policy
from eve_gym.policies.serve import PolicyServer
name, port, die_at = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
inner = load_policy(name)
class Dying:
    metadata, checkpoint_dir, card, layout, calls = inner.metadata, inner.checkpoint_dir, inner.card, inner.layout, 0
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


def serve_cli(*extra: str, port: int = 0):
    return start_server(
        [sys.executable, "-m", "eve_gym.cli.serve_policy", "--policy", PIXEL, "--port", str(port), *extra], cwd=REPO
    )


def run(out: Path, arms: tuple[str, ...], policy: str | None = None) -> list[dict]:
    from eve_gym.eval.config import EvalConfig
    from eve_gym.eval.evaluate import run_eval
    from eve_gym.eval.presets import ARMS

    cfg = EvalConfig(
        tasks=(TASK,),
        arms=tuple(ARMS[a] for a in arms),
        episodes=1,
        policy=policy,
        out=str(out),
        max_episode_steps=STEPS,
    )
    run_eval(cfg, argv=["test"], progress=False)
    recs = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    return sorted(recs, key=lambda r: (r["arm"], r["episode_id"]))


#: what an episode's outcome is: success, length, label, verifier calls, interventions
OUTCOME = ("success_once", "success_at_end", "length", "failure_label", "verifier_calls", "interventions")


def comparable(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if k not in ("latency", "wall_s")}


@pytest.fixture(scope="module")
def in_process(tmp_path_factory):
    """The in-process records of the arms compared below (the task's shipped default policy)."""
    return run(tmp_path_factory.mktemp("local"), ("base", "always_pivot_hold", "always_pivot_select"))


def test_openpi_client_sends_named_images_to_eve_serve_policy():
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from eve_gym.policies.factory import load_policy

    proc, url = serve_cli()
    try:
        host, port = url.removeprefix("ws://").split(":")
        client = WebsocketClientPolicy(host=host, port=int(port))
        inputs = client.get_server_metadata()[wire.META_INPUTS]
        assert inputs["observation/image"]["shape"] == [64, 64, 3] and inputs["observation/image"]["frames"] == 2
        rng = np.random.default_rng(0)
        obs = {
            "observation/image": rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8),
            "observation/state": rng.normal(size=(2, 25)).astype(np.float32),
            "prompt": "put the red cube on the plate",
            "eve/seed": 7,
        }
        out = client.infer(obs)
        local = load_policy(PIXEL)
        flat = np.concatenate([obs["observation/state"], obs["observation/image"].reshape(2, -1)], -1)
        want = local.sample(
            torch.from_numpy(flat[None].astype(np.float32)), 1, generator=torch.Generator().manual_seed(7)
        )[0, 0]
        assert out["actions"].shape == (16, 4) and out["actions"].dtype == np.float32
        torch.testing.assert_close(torch.from_numpy(np.array(out["actions"])), want, rtol=0, atol=0)
        with pytest.raises(RuntimeError, match=r"'observation/image' must be uint8, got dtype float32"):
            client.infer({**obs, "observation/image": obs["observation/image"].astype(np.float32)})
        with pytest.raises(RuntimeError, match="request has no 'prompt'"):
            client.infer({k: v for k, v in obs.items() if k != "prompt"})
        assert client.infer(obs)["actions"].shape == (16, 4)  # the connection survived both errors
    finally:
        stop(proc)


@pytest.mark.sim
@pytest.mark.slow
def test_steered_over_named_fields_through_a_restart_equals_in_process(in_process, tmp_path):
    port = free_port()
    dying, _ = start_server([sys.executable, "-c", DYING_SERVER, PIXEL, str(port), "3"], cwd=REPO)
    restarted = {}

    def restart() -> None:  # a supervisor: when the server dies, start it again on the same port
        dying.wait()
        restarted["proc"], _ = serve_cli(port=port)

    watcher = threading.Thread(target=restart, daemon=True)
    watcher.start()
    try:
        remote = run(
            tmp_path / "remote", ("base", "always_pivot_hold"), f"ws://127.0.0.1:{port}?max_retries=9&backoff_s=0.25"
        )
        assert dying.returncode == 3, "the first server did not die mid-run"
    finally:
        stop(dying)
        watcher.join(timeout=120)
        if "proc" in restarted:
            stop(restarted["proc"])
    local = [r for r in in_process if r["arm"] in ("base", "always_pivot_hold")]
    steered = next(r for r in remote if r["arm"] == "always_pivot_hold")
    assert steered["error"] is None and steered["interventions"] > 0 and steered["verifier_calls"] > 0
    assert [comparable(r) for r in remote] == [comparable(r) for r in local]


@pytest.mark.sim
@pytest.mark.slow
def test_plain_infer_only_steers_by_selection_with_the_in_process_outcomes(in_process, tmp_path):
    proc, url = serve_cli("--methods", "infer")
    try:
        (remote,) = run(tmp_path / "plain", ("always_pivot_select",), url)
    finally:
        stop(proc)
    (local,) = [r for r in in_process if r["arm"] == "always_pivot_select"]
    assert remote["error"] is None and remote["interventions"] > 0
    assert {k: remote[k] for k in OUTCOME} == {k: local[k] for k in OUTCOME}


@pytest.mark.sim
@pytest.mark.slow
def test_the_pi0_stand_in_behind_openpis_interface_is_steered_end_to_end(in_process, tmp_path):
    """eve-serve-policy --openpi-stand-in: the pixel flow policy as an openpi ``infer(obs, noise=)`` object,
    served by OpenPIAdapter (batched K, guided through its flow velocity), steered by Pivot at every replan."""
    proc, url = serve_cli("--openpi-stand-in")
    try:
        (remote,) = run(tmp_path / "pi0", ("always_pivot_hold",), url)
    finally:
        stop(proc)
    (local,) = [r for r in in_process if r["arm"] == "always_pivot_hold"]
    assert remote["error"] is None and remote["interventions"] > 0 and remote["verifier_calls"] > 0
    # the K copies of the observation are encoded in one batch of K (in-process: once, then repeated), so
    # scores agree to float rounding (~1e-6) and the outcomes exactly
    assert {k: remote[k] for k in OUTCOME} == {k: local[k] for k in OUTCOME}
    assert remote["stac_max"] == pytest.approx(local["stac_max"], abs=1e-4)
