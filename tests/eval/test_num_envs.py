"""eve-eval --num-envs B: the records of single-env runs, and the bad input refused before any env is built."""

from __future__ import annotations

import json

import pytest
import torch

from eve_gym.eval.config import EvalConfig
from eve_gym.eval.presets import ARMS
from eve_gym.eval.worker import group_jobs

#: the record fields that must not depend on B (timings do)
SAME = (
    "success_once",
    "success_at_end",
    "length",
    "failure_label",
    "events",
    "triggers",
    "verifier_calls",
    "interventions",
    "abstentions",
    "fallbacks",
    "diverged",
    "stac_max",
    "stac_cum",
    "error",
)


def _records(folder) -> dict:
    recs = [json.loads(line) for line in (folder / "episodes.jsonl").read_text().splitlines()]
    return {(r["task"], r["arm"], r["episode_id"]): r for r in recs}


def test_group_jobs_keeps_one_task_and_arm_per_group():
    jobs = [("T", 0, 0, None), ("T", 1, 0, None), ("T", 0, 1, "v.mp4"), ("U", 0, 0, None), ("T", 0, 2, None)]
    assert group_jobs(jobs, 2) == [
        ("T", 0, (0, 1), (None, "v.mp4")),
        ("T", 0, (2,), (None,)),
        ("T", 1, (0,), (None,)),
        ("U", 0, (0,), (None,)),
    ]


def test_config_refuses_a_bad_batch_backend_or_device():
    with pytest.raises(ValueError, match="`num_envs` must be an int >= 1"):
        EvalConfig(num_envs=0)
    with pytest.raises(ValueError, match="`sim_backend` must be 'cpu' or 'gpu'"):
        EvalConfig(sim_backend="tpu")
    with pytest.raises(ValueError, match="`device` must be 'cpu', 'cuda' or 'auto'"):
        EvalConfig(device="mps")


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--tasks", "Pendulum-v1", "--num-envs", "2"], "--num-envs 2: task 'Pendulum-v1' is a plain Gymnasium env"),
        (["--arms", "rollout_ceiling", "--num-envs", "4"], "--num-envs 4: arm 'rollout_ceiling' uses the rollout"),
        (["--num-envs", "0"], "--num-envs must be >= 1, got 0"),
        *(
            [
                (["--sim-backend", "gpu", "--num-envs", "4"], "--sim-backend gpu needs a CUDA device"),
                (["--device", "cuda"], "--device cuda needs a CUDA device"),
            ]
            if not torch.cuda.is_available()
            else []
        ),
    ],
)
def test_eve_eval_stops_with_one_line_and_exit_2_before_any_env_is_built(tmp_path, capsys, monkeypatch, flags, message):
    import eve_gym.sim
    from eve_gym.cli.eval import main

    def no_env(*a, **k):
        raise AssertionError("an env was built")

    monkeypatch.setattr(eve_gym.sim, "build_env", no_env)
    with pytest.raises(SystemExit) as e:
        main(["--preset", "smoke", "--episodes", "1", "--out", str(tmp_path / "run"), *flags])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("eve-eval: error: ") and message in err[0], err
    assert not (tmp_path / "run" / "manifest.json").exists()


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("task, horizon", [("PickCube-v1@qpos0.1", 64), ("StackCube-v1", 40)])
def test_num_envs_4_gives_the_records_of_single_env_runs(tmp_path, monkeypatch, task, horizon):
    """base, ensemble, always and always_err0.5 at B = 1 and at B = 4: the same record, episode by episode.

    5 episodes, so one row is reset alone with the fifth episode's seed while the other rows go on;
    on PickCube the steered arms' episodes end at different steps within the batch. Cheap settings
    that both runs share: K = 4, short horizons, and the verifier input rendered from the sensor view
    alone (one render per call, not two). The scene is rebuilt at every reset (ManiSkill's protocol,
    the default): without it an env's next episode depends on the one before (PhysX keeps state),
    and the records of B = 1 and B = 4 were seen to differ."""
    import dataclasses

    from eve_gym.eval.evaluate import run_eval

    monkeypatch.setenv("EVE_VERIFIER_VIEW", "sensor")
    cfg = EvalConfig(
        tasks=(task,),
        arms=tuple(ARMS[a] for a in ("base", "ensemble", "always", "always_err0.5")),
        episodes=5,
        num_candidates=4,
        max_episode_steps=horizon,
        audit=False,
        seed=1000,
        out=str(tmp_path / "b1"),
    )
    run_eval(cfg, argv=["test"], progress=False)
    run_eval(dataclasses.replace(cfg, num_envs=4, out=str(tmp_path / "b4")), argv=["test"], progress=False)
    one, four = _records(tmp_path / "b1"), _records(tmp_path / "b4")
    assert set(one) == set(four) and len(one) == 4 * 5
    for key, rec in one.items():
        assert rec["error"] is None, (key, rec["error"])
        assert {f: rec[f] for f in SAME} == {f: four[key][f] for f in SAME}, key
    assert any(r["verifier_calls"] for r in one.values())  # the steered arms asked
    assert any(r["interventions"] for r in one.values())
    if task.startswith("PickCube"):  # episodes of different lengths in one batch
        assert any(len({one[(task, arm, i)]["length"] for i in range(4)}) > 1 for arm in ("ensemble", "always"))
    manifest = json.loads((tmp_path / "b4" / "manifest.json").read_text())
    assert manifest["config"]["num_envs"] == 4
