"""End-to-end claims of the README, each on real ManiSkill3 envs, the real shipped policy and real servers.

* an env failure mid-episode becomes an error record, the env is rebuilt, the run goes on;
* steering with guidance differs from re-sampling at guidance scale 0 on the same real stack;
* MS-HAB labels come out of EpisodeOutcome on a real env: a success and a failure label, the
  same as the committed records of those seeds;
* ``eve-eval --verifiers vlm`` runs the VLM verifiers against a loopback OpenAI-compatible server.

(Sharding, ``eve-eval merge`` and ``--workers 2``: tests/eval/test_seeding.py.)
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from eve_gym.eval.config import EvalConfig
from eve_gym.eval.presets import ARMS
from eve_gym.runs import RunDirectory, read_records

pytestmark = pytest.mark.sim

ROOT = Path(__file__).resolve().parent.parent


def _run(cfg: EvalConfig) -> list[dict]:
    from eve_gym.eval.evaluate import run_eval

    run_eval(cfg, argv=["test"], progress=False)
    return sorted(RunDirectory(cfg.out).read_records(), key=lambda r: r["episode_id"])


# ------------------------------------------------------------------ an env failure is a record
def test_env_failure_is_an_error_record_and_the_env_is_rebuilt(tmp_path, monkeypatch):
    from eve_gym.eval import runner

    builds: list[runner.ArmRuntime] = []
    init = runner.ArmRuntime.__init__

    def build(self, *args, **kwargs):
        init(self, *args, **kwargs)
        builds.append(self)
        if len(builds) == 1:  # a fault in the first env: its 5th physics step raises
            env, step, calls = self.env.unwrapped, self.env.unwrapped.step, [0]

            def faulty_step(action):
                calls[0] += 1
                if calls[0] == 5:
                    raise RuntimeError("injected PhysX failure")
                return step(action)

            env.step = faulty_step

    monkeypatch.setattr(runner.ArmRuntime, "__init__", build)
    cfg = EvalConfig(tasks=("PickCube-v1",), arms=(ARMS["base"],), episodes=2, num_candidates=2, workers=1,
                     audit=False, max_episode_steps=16, out=str(tmp_path / "run"))
    first, second = _run(cfg)
    assert "RuntimeError: injected PhysX failure" in first["error"] and first["length"] == 0
    assert len(builds) == 2 and builds[0] is not builds[1]  # the broken env was closed and rebuilt
    assert second["error"] is None and second["length"] == 16
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["per_task"]["PickCube-v1"]["base"]["success"]["errors"] == 1


# ------------------------------------------------------------------ guidance is not re-sampling
def _steered(scale: float):
    import eve_gym
    from eve_gym.tasks.adapters import make_task_env
    from eve_gym.verifiers.oracle import OracleVerifier

    policy = eve_gym.load_policy("PickCube-v1-diffusion")
    task, env = make_task_env("PickCube-v1@qpos0.1", policy.metadata.control_mode, max_episode_steps=40)
    return eve_gym.make_steered(env, policy, task=task, verifiers=[OracleVerifier("pivot", target_fn=task.oracle)],
                                num_candidates=8, threshold=0.0, triggers=("always",), guidance_scale=scale,
                                guidance_steps=6, track_events=False, seed=0)


@pytest.mark.slow
def test_guided_steering_differs_from_resampling_at_scale_zero_on_the_real_stack():
    """Same seed, same verifier: at scale 2 the executed chunk is pulled toward the oracle's choice; at
    scale 0 it is only a fresh sample (the README's `always` vs `always_resample`)."""
    from eve_gym.wrappers import nominal_chunk

    out = {}
    for scale in (0.0, 2.0):
        env = _steered(scale)
        try:
            _, info = env.reset(seed=1000)
            dists, refs, tcp = [], [], None
            for _ in range(3):
                refs.append(info["eve"]["verifiers"]["reference"].clone())
                _, _, term, trunc, info = env.step(nominal_chunk(info))
                inc = info["eve"]["incorporation"]
                assert bool(inc["applied"][0])
                dists.append(float(inc["ref_distance"][0]))
            tcp = env.unwrapped.agent.tcp.pose.p[0].clone()
        finally:
            env.close()
        out[scale] = (dists, refs, tcp)
    (d0, r0, tcp0), (d2, r2, tcp2) = out[0.0], out[2.0]
    torch.testing.assert_close(r0[0], r2[0])  # the first reference is the same: only the incorporation differs
    assert d2[0] < 0.7 * d0[0], (d0, d2)  # guidance pulls the executed chunk toward the reference
    assert all(a < b for a, b in zip(d2, d0)), (d0, d2)
    assert float((tcp0 - tcp2).norm()) > 1e-3  # and the robot ends somewhere else


# ------------------------------------------------------------------ MS-HAB labels on a real env
@pytest.mark.slow
def test_episode_outcome_labels_on_a_real_env_reproduce_the_committed_records(tmp_path):
    """Seeds 1000 and 1001 of nominal PickCube (base arm, K = 8): a straightforward success at step 60 and a
    too-slow failure (grasped, never placed), labelled by EpisodeOutcome. The committed records are the pinned
    replay folder's (docs/results/replay, made under eve_gym/numerics.py's pin): the nominal sweep in
    docs/results/shifts_PickCube-v1 predates the pin, and its seed 1001 (cant_grasp there) is one of the episodes
    whose outcome depends on the CPU's kernels (docs/claims.md)."""
    committed = read_records(ROOT / "docs/results/replay/PickCube-v1_diffusion")
    want = {r["episode_id"]: r for r in committed if r["task"] == "PickCube-v1" and r["arm"] == "base"}
    assert [want[i]["failure_label"] for i in (0, 1)] == ["straightforward_success", "too_slow_failure"]
    cfg = EvalConfig(tasks=("PickCube-v1",), arms=(ARMS["base"],), episodes=2, num_candidates=8, workers=1,
                     audit=False, out=str(tmp_path / "run"))
    got = _run(cfg)
    for r in got:
        w = want[r["episode_id"]]
        assert r["error"] is None
        assert (r["failure_label"], r["success_once"], r["length"]) == (w["failure_label"], w["success_once"],
                                                                         w["length"]), r["episode_id"]
        assert r["subtask"] == "pick" and r["events"] == w["events"]


@pytest.mark.slow
@pytest.mark.parametrize("folder, task, seed, labels", [
    ("steering_FetchOpen-v1_ddamp30", "FetchOpen-v1@ddamp30", 1003, ["slightly_open_failure", "open_success"]),
    ("steering_FetchPick-v1_qpos1.0", "FetchPick-v1@qpos1.0", 1005, ["cant_grasp_failure", "straightforward_success"]),
])
def test_fetch_outcome_labels_of_the_trained_policies_reproduce_the_committed_records(tmp_path, folder, task, seed,
                                                                                      labels):
    """MS-HAB labels from real rollouts of the shipped joint-space Fetch policies (base arm, K = 40): two committed
    episodes per subtask, one failure and one success, replay to the same label, length and events."""
    committed = read_records(ROOT / "docs/results" / folder)
    want = {r["seed"]: r for r in committed if r["arm"] == "base"}
    assert [want[s]["failure_label"] for s in (seed, seed + 1)] == labels
    cfg = EvalConfig(tasks=(task,), arms=(ARMS["base"],), episodes=2, seed=seed, num_candidates=40, workers=1,
                     audit=False, out=str(tmp_path / "run"))
    for r in _run(cfg):
        w = want[r["seed"]]
        assert r["error"] is None
        assert (r["failure_label"], r["success_once"], r["length"], r["events"]) == (
            w["failure_label"], w["success_once"], w["length"], w["events"]), r["seed"]


# ------------------------------------------------------------------ eve-eval --verifiers vlm
@pytest.mark.vlm
@pytest.mark.slow
def test_eve_eval_with_vlm_verifiers_against_a_loopback_server(tmp_path, monkeypatch):
    from eve_gym.cli import eval as cli
    from eve_gym.testing.vlm_server import ScriptedVLMServer

    real_resolve = cli.resolve

    def short(args):  # the smoke preset with a 24-step horizon, to keep the test cheap
        return dataclasses.replace(real_resolve(args), max_episode_steps=24)

    monkeypatch.setattr(cli, "resolve", short)
    out = tmp_path / "run"
    with ScriptedVLMServer(replies=["valid"]) as server:
        cli.main(["--preset", "smoke", "--episodes", "1", "--arms", "base", "always", "--verifiers", "vlm",
                  "--vlm-base-url", server.base_url, "--vlm-model", server.model, "--out", str(out)])
        chats = [r for r in server.requests if r["path"].endswith("/chat/completions")]
    recs = {r["arm"]: r for r in RunDirectory(out).read_records()}
    steered = recs["always"]
    assert steered["error"] is None and recs["base"]["verifier_calls"] == 0
    # every replan asked both VLM verifiers over HTTP and used their (scripted, valid) answers
    assert steered["verifier_calls"] == len(chats) > 0 and steered["abstentions"] == 0
    assert steered["triggers"] >= steered["interventions"] >= 1
    assert all(r["json"]["model"] == server.model for r in chats)
    images = [c for r in chats for m in r["json"]["messages"] if isinstance(m["content"], list)
              for c in m["content"] if c.get("type") == "image_url"]
    assert images and all(c["image_url"]["url"].startswith("data:image/") for c in images)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["verifier"]["backend"] == "vlm"
    assert any((out / "verifier_calls").rglob("*")), "no verifier call was audited"
    assert np.isfinite(steered["stac_max"])
