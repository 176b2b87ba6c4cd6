"""eve-eval --num-envs B: the records of single-env runs, and the bad input refused before any env is built."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import pytest
import torch

from eve_gym.eval.config import EvalConfig, VerifierBackendConfig
from eve_gym.eval.presets import ARMS
from eve_gym.eval.worker import group_jobs
from eve_gym.runs import merge_runs, read_records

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
    return {(r["task"], r["arm"], r["episode_id"]): r for r in read_records(folder)}  # .jsonl or .jsonl.gz


def _same_records(got: dict, want: dict) -> None:
    """``got`` holds exactly ``want``'s keys (a subset of a reference run), each with the same outcome fields."""
    assert got, "no records"
    assert set(got) <= set(want), sorted(set(got) - set(want))
    for key, rec in got.items():
        assert rec["error"] is None, (key, rec["error"])
        same = {f: rec[f] for f in SAME} | {"faults": rec.get("faults")}
        assert same == {f: want[key][f] for f in SAME} | {"faults": want[key].get("faults")}, key


def test_group_jobs_keeps_one_task_and_arm_per_group():
    jobs = [("T", 0, 0, None), ("T", 1, 0, None), ("T", 0, 1, "v.mp4"), ("U", 0, 0, None), ("T", 0, 2, None)]
    assert group_jobs(jobs, 2) == [
        ("T", 0, (0, 1), (None, "v.mp4")),
        ("T", 0, (2,), (None,)),
        ("T", 1, (0,), (None,)),
        ("U", 0, (0,), (None,)),
    ]


def test_the_fault_counter_files_each_fault_under_its_env_row():
    from eve_gym.eval.worker import _FaultCounter
    from eve_gym.verifiers.base import VerifierOutput

    counter = _FaultCounter(None)
    for row, err in ((1, "timeout: x"), (0, "http: HTTP 500 from u: y"), (1, "timeout: z")):
        counter.record(VerifierOutput("pivot", None, parse_status="error", error=err), {"env_idx": row, "step": 8})
    counter.record(VerifierOutput("pivot", None, parse_status="abstain"), {"env_idx": 0})  # no fault
    assert counter.by_row == {1: {"timeout": 2}, 0: {"http_5xx": 1}}
    assert counter.counts == {"timeout": 2, "http_5xx": 1}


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
@pytest.mark.parametrize(
    "task, horizon, arms",
    [
        # base, the STAC-triggered ensemble, and the every-replan arm with the oracle's injected errors (each row's
        # own seeded error stream; the plain `always` arm runs the same code without that stream: StackCube's)
        pytest.param("PickCube-v1@qpos0.1", 64, ("base", "ensemble", "always_err0.5"), id="PickCube-v1@qpos0.1-64"),
        # the second task checks the batched env (two cubes, its own reset) with one verifying arm: base, ensemble
        # and the oracle's injected errors (always_err0.5: each row's own seeded error stream) at B = 4 are held on
        # PickCube, and the steered records depend on the env's states too (every reset, step and render path of
        # the batched StackCube env runs in the one arm; 107 s in the last CI with both verifying arms)
        pytest.param("StackCube-v1", 40, ("always",), id="StackCube-v1-40"),
    ],
)
def test_num_envs_4_gives_the_records_of_single_env_runs(tmp_path, monkeypatch, task, horizon, arms):
    """The arms at B = 1 and at B = 4: the same record, episode by episode (PickCube: base, ensemble and
    always_err0.5; StackCube: always).

    5 episodes, so one row is reset alone with the fifth episode's seed while the other rows go on;
    on PickCube the steered arms' episodes end at different steps within the batch. Cheap settings
    that both runs share: K = 4, short horizons, and the verifier input rendered from the sensor view
    alone (one render per call, not two). The scene is rebuilt at every reset (ManiSkill's protocol,
    the default): without it an env's next episode depends on the one before (PhysX keeps state),
    and the records of B = 1 and B = 4 were seen to differ."""
    from eve_gym.eval.evaluate import run_eval

    monkeypatch.setenv("EVE_VERIFIER_VIEW", "sensor")
    cfg = EvalConfig(
        tasks=(task,),
        arms=tuple(ARMS[a] for a in arms),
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
    assert set(one) == set(four) and len(one) == len(arms) * 5
    _same_records(four, one)
    assert any(r["verifier_calls"] for r in one.values())  # the steered arms asked
    assert any(r["interventions"] for r in one.values())
    if task.startswith("PickCube"):  # episodes of different lengths in one batch
        assert any(len({one[(task, arm, i)]["length"] for i in range(4)}) > 1 for arm in ("ensemble", "always_err0.5"))
    manifest = json.loads((tmp_path / "b4" / "manifest.json").read_text())
    assert manifest["config"]["num_envs"] == 4


# ------------------------------------------------------------------ --resume, shards, --workers, videos at B > 1
#: 3 episodes, so at B = 2 the third starts on a row reset alone; the steered arm asks the oracle verifiers
SMALL = dict(tasks=("PickCube-v1@qpos0.1",), episodes=3, num_candidates=4, max_episode_steps=24, audit=False, seed=1000)


def _run(cfg) -> None:
    from eve_gym.eval.evaluate import run_eval

    run_eval(cfg, argv=["test"], progress=False)


def _frames(path) -> np.ndarray:
    import cv2

    cap, frames = cv2.VideoCapture(str(path)), []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    return np.array(frames)


#: the three tests that share the module's B = 1 reference run on one xdist worker (`make test` uses
#: --dist loadgroup), so that the reference runs once per suite, not once per worker
B1_GROUP = pytest.mark.xdist_group("num_envs_b1")


@pytest.fixture(scope="module")
def single_env_run(tmp_path_factory):
    """The B = 1 reference: base and always, with the videos of episodes 0 and 1."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("EVE_VERIFIER_VIEW", "sensor")
        out = tmp_path_factory.mktemp("b1")
        _run(EvalConfig(arms=(ARMS["base"], ARMS["always"]), videos=2, out=str(out), **SMALL))
    recs = _records(out)
    assert len(recs) == 2 * 3 and any(r["verifier_calls"] for r in recs.values())
    return out, recs


@B1_GROUP
@pytest.mark.sim
@pytest.mark.slow
def test_num_envs_2_with_videos_and_resume_gives_the_records_of_the_single_env_run(tmp_path, monkeypatch,
                                                                                     single_env_run):
    """--num-envs 2 --videos 2: the B = 1 records and the same video frames; then the run cut after its first
    record with a half-written line (a crash) and resumed at B = 2 gives them again."""
    ref_dir, ref = single_env_run
    monkeypatch.setenv("EVE_VERIFIER_VIEW", "sensor")
    cfg = EvalConfig(arms=(ARMS["always"],), videos=2, num_envs=2, out=str(tmp_path / "run"), **SMALL)
    _run(cfg)
    _same_records(_records(tmp_path / "run"), ref)
    assert len(_records(tmp_path / "run")) == 3
    videos = sorted(p.name for p in (tmp_path / "run" / "videos").iterdir())
    assert videos == [f"PickCube-v1_qpos0.1__always__ep{i}.mp4" for i in (0, 1)]
    for name in videos:
        want, got = _frames(ref_dir / "videos" / name), _frames(tmp_path / "run" / "videos" / name)
        assert len(want) > 1 and want.shape == got.shape and np.array_equal(want, got), name
    episodes = tmp_path / "run" / "episodes.jsonl"
    first = episodes.read_text().splitlines()[0]
    episodes.write_text(first + "\n" + first[: len(first) // 2])  # one whole record and a cut one
    _run(dataclasses.replace(cfg, resume=True, videos=0))
    resumed = _records(tmp_path / "run")
    assert len(resumed) == 3 and len(episodes.read_text().splitlines()) == 3
    _same_records(resumed, ref)


@B1_GROUP
@pytest.mark.sim
@pytest.mark.slow
def test_num_envs_2_shards_merged_give_the_records_of_the_single_env_run(tmp_path, monkeypatch, single_env_run):
    """Two shards at --num-envs 2 (episodes 0, 2 and 1), merged into the compressed form: the B = 1 records."""
    _, ref = single_env_run
    monkeypatch.setenv("EVE_VERIFIER_VIEW", "sensor")
    for shard in (0, 1):
        _run(EvalConfig(arms=(ARMS["always"],), num_envs=2, shard_id=shard, num_shards=2,
                        out=str(tmp_path / f"s{shard}"), **SMALL))
    stats = merge_runs([tmp_path / "s0", tmp_path / "s1"], tmp_path / "merged", compress=True)
    assert stats == {"records": 3, "duplicates": 0, "conflicts": 0}
    assert (tmp_path / "merged" / "episodes.jsonl.gz").is_file()
    merged = _records(tmp_path / "merged")
    assert len(merged) == 3
    _same_records(merged, ref)


@B1_GROUP
@pytest.mark.sim
@pytest.mark.slow
def test_num_envs_2_in_two_worker_processes_gives_the_records_of_the_single_env_run(tmp_path, monkeypatch,
                                                                                      single_env_run):
    """--workers 2 --num-envs 2: one (task, arm) group per worker process, the B = 1 records."""
    _, ref = single_env_run
    monkeypatch.setenv("EVE_VERIFIER_VIEW", "sensor")  # inherited by the worker processes
    _run(EvalConfig(arms=(ARMS["base"], ARMS["always"]), num_envs=2, workers=2, out=str(tmp_path / "run"), **SMALL))
    got = _records(tmp_path / "run")
    assert set(got) == set(ref)
    _same_records(got, ref)


# ------------------------------------------------------------------ faults counted in their own row's record
def _faulty_vlm():
    """Replies by content: a third of the requests (by a hash of their messages, the rendered image included)
    get text with no JSON (a counted ``malformed`` fault), the others a valid answer; so which episode meets a
    fault depends on the episode only, never on B or on the order the rows ask in."""
    from eve_gym.testing.vlm_server import payload_from_schema

    def reply(request: dict) -> str:
        digest = hashlib.sha256(json.dumps(request.get("messages"), sort_keys=True).encode()).digest()
        if digest[0] % 3 == 0:
            return "The red path looks best, but no JSON from me."
        schema = (request.get("response_format") or {}).get("json_schema", {}).get("schema")
        return json.dumps(payload_from_schema(schema) if schema else {"chosen_trajectory": "none"})

    return reply


@pytest.mark.sim
@pytest.mark.vlm
@pytest.mark.slow
def test_num_envs_2_counts_each_verifier_fault_in_the_record_of_its_own_episode(tmp_path, monkeypatch):
    """A VLM (a real loopback server) that answers malformed text to some requests: at B = 2 each record's
    ``faults`` and ``abstentions`` are those of the same episode at B = 1, and each record's faults add up to its
    own abstentions (a shared counter would put one row's faults in the record of the row that ends first)."""
    from eve_gym.testing import ScriptedVLMServer

    monkeypatch.setenv("EVE_VERIFIER_VIEW", "sensor")
    with ScriptedVLMServer(replies=_faulty_vlm()) as server:
        verifier = VerifierBackendConfig(backend="vlm", vlm_base_url=(server.base_url,), vlm_model=server.model,
                                         vlm_timeout_s=30.0, image_size=112, sensor_size=64)
        cfg = EvalConfig(tasks=("PickCube-v1",), arms=(ARMS["always"],), episodes=3, num_candidates=4,
                         max_episode_steps=24, audit=False, seed=1000, verifier=verifier, out=str(tmp_path / "b1"))
        _run(cfg)
        _run(dataclasses.replace(cfg, num_envs=2, out=str(tmp_path / "b2")))
    one, two = _records(tmp_path / "b1"), _records(tmp_path / "b2")
    assert set(one) == set(two) and len(one) == 3
    _same_records(two, one)
    for key, rec in two.items():
        assert sum((rec.get("faults") or {}).values()) == rec["abstentions"], key
    assert sum(sum((r.get("faults") or {}).values()) for r in one.values()) > 0  # faults were met
