"""eve-eval on a real local Ray cluster: the local executor's records, retries of a killed actor's episode."""
from __future__ import annotations

import dataclasses
import json
import os

import pytest

from eve_gym.eval.config import EvalConfig
from eve_gym.eval.presets import ARMS
from eve_gym.runs import RunDirectory, record_key, without_timings

if os.environ.get("CI") == "true":  # NOTE: CI installs the ray extra: a missing ray fails there, never skips
    import ray
else:
    ray = pytest.importorskip("ray", reason="LOUD SKIP: the ray extra is not installed (pip install -e .[ray])")

# one Ray cluster and one local reference run (module fixtures) for both tests: one xdist worker runs them, with
# test_worker_death's Ray tests (`make test` uses --dist loadgroup), so that one local Ray cluster runs at a time;
# the per-test cap is setup.cfg's `timeout = 600` (94 s and 55 s in the last CI, before K and the horizon were cut)
pytestmark = [pytest.mark.sim, pytest.mark.slow, pytest.mark.xdist_group("ray")]

# smaller than the smoke preset (K = 8, the task's 50 steps): the records are compared run against run, so K = 4
# and 24 steps (3 replans, each verified by the oracle in the steered arm) hold the same property at half the cost;
# 2 episodes, the base arm and one arm verified (oracle) at every replan
CFG = EvalConfig(tasks=("PickCube-v1@qpos0.2",), arms=(ARMS["base"], ARMS["always"]), episodes=2,
                 num_candidates=4, max_episode_steps=24, workers=1, audit=False)


def _comparable(records) -> dict:
    """Records by (arm, task, episode) without their timings, as canonical JSON."""
    out = {}
    for r in records:
        out[record_key(r)] = json.dumps(without_timings(r), sort_keys=True, default=str)
    return out


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=128 * 1024 ** 2, log_to_driver=False)
    try:
        yield
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def local_records(tmp_path_factory):
    from eve_gym.eval.evaluate import run_eval

    out = tmp_path_factory.mktemp("local")
    run_eval(dataclasses.replace(CFG, out=str(out)), argv=["test"], progress=False)
    recs = RunDirectory(out).read_records()
    assert len(recs) == 4 and not any(r["error"] for r in recs), [r["error"] for r in recs]
    return _comparable(recs)


def test_ray_executor_gives_the_local_records_and_resumes(cluster, local_records, tmp_path):
    from eve_gym.eval.evaluate import run_eval

    out = tmp_path / "ray"
    cfg = dataclasses.replace(CFG, out=str(out))
    run_eval(cfg, argv=["test"], progress=False, executor="ray")
    run = RunDirectory(out)
    assert _comparable(run.read_records()) == local_records
    # resume: drop the last record, as if the driver died before writing it; only that one is re-run
    lines = run.episodes_path.read_text().splitlines()
    run.episodes_path.write_text("\n".join(lines[:3]) + "\n")
    run_eval(dataclasses.replace(cfg, resume=True), argv=["test"], progress=False, executor="ray")
    after = run.episodes_path.read_text().splitlines()
    assert after[:3] == lines[:3] and len(after) == 4
    assert _comparable(run.read_records()) == local_records


def test_killed_actor_episode_is_retried_then_recorded_as_error(cluster, local_records, tmp_path):
    from eve_gym.eval.ray_executor import run_on_ray

    cfg = dataclasses.replace(CFG, out=str(tmp_path / "kill"))
    RunDirectory(cfg.out)
    jobs = [(t, a, i, None) for t in cfg.tasks for i in range(cfg.episodes) for a in range(len(cfg.arms))]
    retried, lost = (CFG.tasks[0], 1, 0, None), (CFG.tasks[0], 1, 1, None)
    killed = []

    def on_submit(actor, job, attempt):  # a real kill of the actor process running that episode
        if (job == retried and attempt == 1) or job == lost:
            killed.append((job, attempt))
            ray.kill(actor, no_restart=True)

    records = []
    stats = run_on_ray(cfg, jobs, records.append, max_retries=1, on_submit=on_submit)
    assert killed == [(retried, 1), (lost, 1), (lost, 2)]
    assert stats["retries"] == 2 and stats["lost"] == 1 and stats["episodes"] == 4
    by_key = {record_key(r): r for r in records}
    lost_key = (cfg.arms[1].name, CFG.tasks[0], 1)
    assert "Ray actor lost 2 times" in by_key[lost_key]["error"]
    assert not by_key[lost_key]["success_once"]
    rest = _comparable(r for k, r in by_key.items() if k != lost_key)
    assert rest == {k: v for k, v in local_records.items() if k != lost_key}
