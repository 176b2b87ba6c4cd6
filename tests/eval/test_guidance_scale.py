"""The guidance scale a steered arm runs at: the arm's own, else the policy's card (issue 37), recorded."""

from __future__ import annotations

import dataclasses

import pytest

from eve_gym.eval.build import arm_guidance_scale
from eve_gym.eval.config import ArmConfig, EvalConfig
from eve_gym.eval.presets import ARMS


class _Flow:
    card = {"policy_type": "flow_matching", "guidance_scale": 7.5}


def test_default_arms_take_the_policys_scale_and_ablations_keep_theirs():
    for name in ("ensemble", "always", "always_pivot_hold", "alg1", "always_pivot", "random0.5_pivot_hold"):
        assert ARMS[name].guidance_scale is None, name
        assert arm_guidance_scale(ARMS[name], _Flow()) == (7.5, "card"), name
    assert arm_guidance_scale(ARMS["always_w5"], _Flow()) == (5.0, "arm")
    assert arm_guidance_scale(ARMS["always_resample"], _Flow()) == (0.0, "arm")  # the scale-0 control stays 0


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), True])
def test_arm_scale_must_be_a_finite_number_or_none(bad):
    with pytest.raises(ValueError, match="`guidance_scale` must be finite and >= 0"):
        ArmConfig("a", verifiers=("pivot",), guidance_scale=bad)


def test_cli_leaves_the_scale_to_the_policy_unless_given():
    from eve_gym.cli.eval import EvalArgs, resolve

    cfg = resolve(EvalArgs(tasks=("PickCube-v1@qpos0.1",), arms=("base", "ensemble"), policy="PickCube-v1-flow"))
    assert [a.guidance_scale for a in cfg.arms] == [None, None]
    cfg = resolve(EvalArgs(tasks=("PickCube-v1@qpos0.1",), arms=("base", "ensemble"), guidance_scale=3.0))
    assert [a.guidance_scale for a in cfg.arms] == [None, 3.0]  # --guidance-scale overrides the steered arms


@pytest.mark.sim
@pytest.mark.slow
def test_default_flow_run_steers_at_the_flow_scale_and_records_it(tmp_path):
    """eve-eval's default arm on a flow policy runs at its card's 7.5 (not DDIM's 2), in the stack, the manifest and
    every steered record; the diffusion policy's at 2; an arm's own scale wins."""
    from eve_gym.eval.evaluate import run_eval
    from eve_gym.eval.runner import ArmRuntime
    from eve_gym.runs import RunDirectory

    task = "PickCube-v1@qpos0.1"
    arms = (ARMS["base"], ARMS["ensemble"], dataclasses.replace(ARMS["always"], name="always_w3", guidance_scale=3.0))
    cfg = EvalConfig(
        tasks=(task,),
        arms=arms,
        episodes=1,
        num_candidates=8,
        workers=1,
        audit=False,
        max_episode_steps=16,
        policy="PickCube-v1-flow",
        out=str(tmp_path / "flow"),
    )
    rt = ArmRuntime(task, ARMS["ensemble"], cfg, None)
    try:
        assert (rt.guidance_scale, rt.guidance_source) == (7.5, "card")
        assert rt.env.get_wrapper_attr("guidance_scale") == 7.5  # GuidedIncorporation steers at it
    finally:
        rt.close()
    run_eval(cfg, argv=["test"], progress=False)
    run = RunDirectory(cfg.out)
    assert run.read_manifest()["extra"]["guidance_scale"] == {
        task: {"ensemble": {"scale": 7.5, "source": "card"}, "always_w3": {"scale": 3.0, "source": "arm"}}
    }
    recs = {r["arm"]: r for r in run.read_records()}
    assert recs["ensemble"]["error"] is None and recs["ensemble"]["extra"]["guidance_scale"] == 7.5
    assert recs["always_w3"]["extra"]["guidance_scale"] == 3.0 and "guidance_scale" not in recs["base"]["extra"]

    diffusion = dataclasses.replace(cfg, policy=None, out=str(tmp_path / "diffusion"))  # the task's shipped default
    rt = ArmRuntime(task, ARMS["ensemble"], diffusion, None)
    try:
        assert (rt.guidance_scale, rt.guidance_source) == (2.0, "card")
        assert rt.env.get_wrapper_attr("guidance_scale") == 2.0
    finally:
        rt.close()


@pytest.mark.sim
def test_remote_policy_takes_the_scale_from_the_servers_card():
    """A ws:// policy reads the scale from the card its server sends in the metadata."""
    from eve_gym.policies.cards import guidance_scale_of
    from eve_gym.policies.factory import load_policy
    from eve_gym.policies.remote import RemoteChunkPolicy
    from eve_gym.policies.serve import PolicyServer

    server = PolicyServer(load_policy("PickCube-v1-flow"), name="PickCube-v1-flow").start()
    try:
        remote = RemoteChunkPolicy(server.url)
        try:
            assert remote.card["guidance_scale"] == 7.5
            assert guidance_scale_of(remote) == (7.5, "card")
        finally:
            remote.close()
    finally:
        server.close()


def test_preflight_stops_on_a_broken_card_scale_before_any_episode(tmp_path):
    import json
    import shutil

    from eve_gym.eval.preflight import ConfigError, preflight
    from eve_gym.policies.factory import CHECKPOINT_DIR

    folder = tmp_path / "flow"
    shutil.copytree(CHECKPOINT_DIR / "PickCube-v1-flow", folder)
    card = json.loads((folder / "card.json").read_text())
    (folder / "card.json").write_text(json.dumps({**card, "guidance_scale": -1}))
    cfg = EvalConfig(
        tasks=("PickCube-v1@qpos0.1",),
        arms=(ARMS["base"], ARMS["ensemble"]),
        policy=str(folder),
        out=str(tmp_path / "run"),
    )
    with pytest.raises(ConfigError, match="`guidance_scale` must be a finite number >= 0, got -1; fix the card"):
        preflight(cfg, check_network=False)
    fixed = dataclasses.replace(cfg, arms=(ARMS["base"], dataclasses.replace(ARMS["ensemble"], guidance_scale=7.5)))
    preflight(fixed, check_network=False)  # an explicit scale does not read the card
    assert not (tmp_path / "run" / "episodes.jsonl").exists()
