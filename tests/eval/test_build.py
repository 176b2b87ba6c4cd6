"""eve_gym.make (eve_gym/eval/build.py) builds the stack that eve-eval runs, for every preset arm; bad input: one line.

The comparison is structural (eve_gym.eval.build.describe: the wrappers outermost first with their settings, the
verifiers with their classes, options and clients, the policy's checkpoint, the env's control mode and horizon),
on stacks built without stepping, around one real ManiSkill3 env per task.
"""

from __future__ import annotations

from pathlib import Path

import pytest

import eve_gym
from eve_gym.cli import eval as cli
from eve_gym.eval.build import build, describe
from eve_gym.eval.preflight import ConfigError
from eve_gym.eval.presets import ARMS
from eve_gym.eval.runner import ArmRuntime
from eve_gym.policies import factory
from eve_gym.tasks import adapters

TASK = "PickCube-v1@qpos0.1"
ROLLOUT_TASK = "Pendulum-v1@mass3"  # where the presets run the rollout arms (docs/any_env.md)


@pytest.fixture(scope="module")
def one_env_per_task():
    """``make_task_env`` builds one real env per task and hands it out again (every call logged: the
    control mode and keyword arguments each build asked for); ``load_policy`` loads each checkpoint once."""
    envs: dict[str, tuple] = {}
    calls: list[tuple] = []
    policies: dict[str, object] = {}
    make_task_env, load_policy = adapters.make_task_env, factory.load_policy

    def shared_env(name, control_mode, **kwargs):
        calls.append((name, control_mode, sorted(kwargs.items())))
        if name not in envs:
            envs[name] = make_task_env(name, control_mode, **kwargs)
        return envs[name]

    def cached_policy(name, **kwargs):
        if name not in policies:
            policies[name] = load_policy(name, **kwargs)
        return policies[name]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(adapters, "make_task_env", shared_env)
        mp.setattr(factory, "load_policy", cached_policy)
        mp.setattr("eve_gym.eval.build.load_policy", cached_policy)  # build_arm's own name for it
        yield calls
    for _, env in envs.values():
        env.close()


def _eve_eval_stack(task: str, arm: str, calls: list, **flags) -> tuple[dict, tuple]:
    cfg = cli.resolve(cli.EvalArgs(tasks=(task,), arms=(arm,), out="unused", **flags))
    rt = ArmRuntime(task, cfg.arms[0], cfg, None)
    return {**describe(rt.env), "guidance_scale": rt.guidance_scale, "threshold": rt.threshold}, calls[-1]


def _make_stack(task: str, arm: str, calls: list, **kwargs) -> tuple[dict, tuple]:
    built = build(task, arm, **kwargs)
    return {**describe(built.env), "guidance_scale": built.guidance_scale, "threshold": built.threshold}, calls[-1]


@pytest.mark.sim
def test_make_builds_what_eve_eval_runs_for_every_preset_arm(one_env_per_task):
    calls, refusals = one_env_per_task, []
    for name, arm in ARMS.items():
        task = ROLLOUT_TASK if arm.verifiers == ("rollout",) else TASK
        try:
            theirs, their_env = _eve_eval_stack(task, name, calls)
        except ValueError as e:  # an arm this policy cannot run (no dispersion threshold, no fiper.json shipped)
            with pytest.raises(ConfigError) as refused:
                _make_stack(task, name, calls)
            assert str(e) in str(refused.value) and "\n" not in str(refused.value), name
            refusals.append(name)
            continue
        ours, our_env = _make_stack(task, name, calls)
        assert ours == theirs, name
        assert our_env == their_env, name  # the same control mode, sensor size and horizon asked of the env
        wrappers = [w for w, _ in ours["wrappers"]]
        if arm.verifiers:  # a steered stack, in the documented order; its verifiers are the arm's
            assert wrappers[:5] == [
                "GuidedIncorporation",
                "VerifierEnsemble",
                "STACMonitor",
                "CandidateSampling",
                "ChunkExecution",
            ], name
            steer = dict(ours["wrappers"])["GuidedIncorporation"]
            assert steer["guidance_scale"] == ours["guidance_scale"], name
            kinds = [v[1]["name"] for v in ours["verifiers"]]
            want = ["rollout"] if arm.verifiers == ("rollout",) else [f"oracle-{k}" for k in arm.verifiers]
            assert kinds == want, name
        else:
            assert wrappers[0] == "STACMonitor" and not ours["verifiers"], name
        if task == TASK:  # the diffusion checkpoint's card: its control mode; the task: its horizon
            assert ours["env"] == {
                "id": "PickCube-v1",
                "control_mode": "pd_ee_delta_pos",
                "max_episode_steps": adapters.TASKS["PickCube-v1"].horizon,
            }, name
            assert ours["policy"].endswith("PickCube-v1-diffusion"), name
        trig = dict(ours["wrappers"])["STACMonitor"]
        assert tuple(trig["triggers"]) == arm.triggers and trig["mode"] == arm.mode, name
    # refused: the dispersion arms (no shipped threshold) and the fiper arms where no fiper.json ships beside the
    # task's default checkpoint (eve-calibrate --fiper --write-checkpoint ships one for PickCube-v1)
    ckpt = factory.load_policy(factory.default_checkpoint("PickCube-v1")).checkpoint_dir
    fiper_shipped = (Path(ckpt) / "fiper.json").is_file()
    assert refusals == [
        n for n, a in ARMS.items() if "dispersion" in a.triggers or ("fiper" in a.triggers and not fiper_shipped)
    ]


@pytest.mark.sim
def test_make_takes_the_scale_policy_and_client_options_eve_eval_takes(one_env_per_task):
    calls = one_env_per_task
    flags = {
        "guidance_scale": 3.0,
        "policy": "PickCube-v1-flow",
        "verifiers": "pixel",
        "vlm_timeout_s": 7.0,
        "image_size": 224,
        "sensor_size": 128,
    }
    theirs, their_env = _eve_eval_stack(TASK, "ensemble", calls, **flags)
    ours, our_env = _make_stack(TASK, "ensemble", calls, **flags)
    assert ours == theirs and our_env == their_env
    assert ours["guidance_scale"] == 3.0 and ours["policy"].endswith("PickCube-v1-flow")
    clients = [client for _, _, client in ours["verifiers"]]
    assert [c["timeout_s"] for c in clients] == [7.0, 7.0] and [c["image_size"] for c in clients] == [224, 224]
    assert ("sensor_size", 128) in our_env[2]
    # the flow policy's own scale (its card) when none is given, as eve-eval
    assert _make_stack(TASK, "ensemble", calls, policy="PickCube-v1-flow")[0]["guidance_scale"] == 7.5


@pytest.mark.parametrize(
    ("own", "overrides", "built_with"),
    [
        ({}, {}, {"sensor_size": 256}),  # the builder's default
        ({"sensor_size": 128}, {}, {"sensor_size": 128}),  # the task's own size wins over the default
        ({"sensor_size": 128}, {"sensor_size": 512}, {"sensor_size": 512}),  # an explicit size wins over both
    ],
)
def test_a_tasks_own_sensor_size_wins_over_the_builders_default(monkeypatch, own, overrides, built_with):
    """What the task env is asked for (make_task_env merges the task's env_kwargs under the builder's kwargs)."""
    seen = []

    class Built(Exception):
        pass

    def capture(name, control_mode, **kwargs):
        task, _ = adapters.get_task(name)
        seen.append({k: v for k, v in {**task.env_kwargs, **kwargs}.items() if k == "sensor_size"})
        raise Built

    monkeypatch.setitem(adapters.TASKS, "PickCube-v1", adapters.TASKS["PickCube-v1"].with_kwargs(**own))
    monkeypatch.setattr(adapters, "make_task_env", capture)
    with pytest.raises(Built):
        eve_gym.make("PickCube-v1", arm="base", **overrides)
    assert seen == [built_with]


@pytest.fixture
def no_env(monkeypatch):
    monkeypatch.setattr(adapters, "make_task_env", lambda *a, **k: pytest.fail("an env was built"))


@pytest.mark.parametrize(
    ("kwargs", "says"),
    [
        ({"arm": "no_such_arm"}, "arm: unknown arm 'no_such_arm'; known: ["),
        ({"verifiers": "gpt"}, "unknown verifier backend 'gpt'; known: oracle, vlm, pixel, rollout"),
        ({"guidance_scael": 2.0}, "unknown option 'guidance_scael'"),
        ({"task": "NoSuchTask-v1"}, "--tasks: unknown task 'NoSuchTask-v1'"),
        ({"task": "PutCubeOnPlate-v1@distract4", "policy": "PutCubeOnPlate-v1-pixel-flow"}, "observes flat pixels"),
        ({"policy": "no-such-checkpoint"}, "cannot be loaded"),
        ({"vlm_timeout_s": 0.0}, "`vlm_timeout_s` must be > 0"),
    ],
)
def test_bad_input_fails_in_one_line_before_any_env_is_built(no_env, kwargs, says):
    kwargs = {"task": "PickCube-v1", **kwargs}
    with pytest.raises(ConfigError) as e:
        eve_gym.make(kwargs.pop("task"), **kwargs)
    assert says in str(e.value) and "\n" not in str(e.value)


def test_eve_verify_refuses_an_unknown_verifier_in_one_line_before_any_env(no_env, tmp_path):
    from eve_gym.cli.verify import VerifyArgs, verify_once

    with pytest.raises(SystemExit, match=r"^eve-verify: unknown verifier 'pivott'; known: .*$"):
        verify_once(VerifyArgs(verifiers=("oracle", "pivott"), out=str(tmp_path)))


def test_eve_verify_refuses_an_unknown_task_in_one_line_before_any_env(no_env, tmp_path):
    from eve_gym.cli import verify

    with pytest.raises(SystemExit, match=r"^eve-verify: error: --tasks: unknown task 'NoSuchTask-v1'[^\n]*$"):
        verify.main(["--task", "NoSuchTask-v1", "--out", str(tmp_path)])
