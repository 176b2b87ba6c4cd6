"""A worker that dies hard (SIGSEGV, SIGKILL) or hangs in an episode: an error record, a new worker, the run goes on.

The faults are injected by construction (:class:`eve_gym.testing.faults.FaultyEpisodes`: the env step of
the named episodes crashes the worker process or blocks for ever) in real worker processes
(``--workers 2``) and real Ray actors. The per-episode limit only ends the hang, which never ends on its
own; the other episodes are a few replans each.
"""

from __future__ import annotations

import dataclasses

import pytest

from eve_gym.eval.config import EvalConfig
from eve_gym.eval.presets import ARMS
from eve_gym.runs import RunDirectory
from eve_gym.testing.faults import FaultyEpisodes, HangAtStartUp

# the per-test cap is setup.cfg's `timeout = 600` (no mark of its own: a mark would win over `--timeout`): the
# hang ends at LIMIT_S, the other episodes are a few replans (each env build and each episode has LIMIT_S), each
# worker's or actor's start-up is bounded by its own STARTUP_S (--startup-timeout-s), so the hang, which never
# ends by construction, need not wait out a start-up bound; 88 s (local) and 199 s (Ray, then one limit of 120 s
# for both) in the last CI, under the 2-worker suite's load
pytestmark = [pytest.mark.sim, pytest.mark.slow]
#: the Ray tests run on one xdist worker with the other Ray module's (`make test` uses --dist loadgroup): one local
#: Ray cluster at a time on the machine, never two clusters of 2 CPUs each competing for its 2 cores
RAY_GROUP = pytest.mark.xdist_group("ray")

LIMIT_S = 60.0
#: the local pool's limit: its workers fork from the fork server (no imports) and each episode's clock starts again
#: once its runtime is built (`episode_started`), so it bounds one 24-step base episode at K = 4 (a few seconds);
#: a Ray actor's limit also covers its env build, hence LIMIT_S there
LOCAL_LIMIT_S = 30.0
#: generous: Ray actors are lost and restarted around the episodes that finish, each start-up under this bound
STARTUP_S = 120.0
CFG = EvalConfig(
    tasks=("PickCube-v1",),
    arms=(ARMS["base"],),
    episodes=5,
    num_candidates=4,
    workers=2,
    max_episode_steps=24,
    audit=False,
    episode_timeout_s=LIMIT_S,
    startup_timeout_s=STARTUP_S,
)
FAULTS = FaultyEpisodes(segv=frozenset({1}), kill=frozenset({2}), hang=frozenset({3}), after_steps=1)


@pytest.fixture(scope="module")
def cluster():
    """One local Ray cluster of 2 CPUs for the module's two Ray tests (one start-up, not one per test)."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=128 * 1024**2, log_to_driver=False)
    try:
        yield
    finally:
        ray.shutdown()


def _check(out, limit_s: float = LIMIT_S) -> None:
    recs = {r["episode_id"]: r for r in RunDirectory(out).read_records()}
    assert sorted(recs) == [0, 1, 2, 3, 4]  # every episode has exactly one record
    for i in (0, 4):  # the run went on around the lost workers
        assert recs[i]["error"] is None and recs[i]["length"] == 24, recs[i]["error"]
    assert "SIGSEGV" in recs[1]["error"] or "lost" in recs[1]["error"], recs[1]["error"]
    assert "SIGKILL" in recs[2]["error"] or "lost" in recs[2]["error"], recs[2]["error"]
    assert f"ran past the {limit_s:g} s limit" in recs[3]["error"]
    assert not any(recs[i]["success_once"] for i in (1, 2, 3))


def test_workers_2_a_dead_or_hung_worker_is_an_error_record_and_the_run_goes_on(tmp_path):
    from eve_gym.eval.evaluate import run_eval

    out = tmp_path / "run"
    cfg = dataclasses.replace(CFG, out=str(out), episode_timeout_s=LOCAL_LIMIT_S)
    summary = run_eval(cfg, argv=["test"], progress=False, episode_fn=FAULTS)
    _check(out, LOCAL_LIMIT_S)
    recs = {r["episode_id"]: r for r in RunDirectory(out).read_records()}
    assert "killed by SIGSEGV during the episode" in recs[1]["error"]
    assert "killed by SIGKILL during the episode" in recs[2]["error"]
    s = summary["per_task"]["PickCube-v1"]["base"]["success"]
    assert (s["n"], s["errors"]) == (2, 3)


@RAY_GROUP
def test_ray_a_dead_or_hung_actor_is_an_error_record_and_the_run_goes_on(tmp_path, cluster):
    from eve_gym.eval.evaluate import run_eval

    # no re-run of a lost actor's episode (--ray-max-retries 0): the crash would only repeat, at one actor start-up
    # each (test_ray_executor's killed actor is re-run, then recorded)
    out = tmp_path / "ray"
    run_eval(
        dataclasses.replace(CFG, out=str(out)),
        argv=["test"],
        progress=False,
        executor="ray",
        ray_max_retries=0,
        episode_fn=FAULTS,
    )
    _check(out)
    recs = {r["episode_id"]: r for r in RunDirectory(out).read_records()}
    for i in (1, 2):
        assert recs[i]["error"].startswith("Ray actor lost once (max_retries=0)"), recs[i]["error"]


@RAY_GROUP
def test_ray_actors_that_hang_at_start_up_are_replaced_then_stop_the_run_in_one_line(tmp_path, cluster):
    from eve_gym.eval.evaluate import RunAborted, run_eval

    # every actor hangs while it unpickles its job function: no healthy actor must start in time, so the limit
    # can be short; each is killed and another started, until three in a row stop the run; nothing recorded.
    # No --startup-timeout-s: the start-up gets the episode's limit (the default)
    never = HangAtStartUp(str(tmp_path / "never"), always=True)
    cfg = dataclasses.replace(CFG, out=str(tmp_path / "run"), episodes=3, episode_timeout_s=5.0, startup_timeout_s=None)
    with pytest.raises(RunAborted, match=r"^4 Ray actors in a row did not start within the 5 s limit") as exc:
        run_eval(cfg, argv=["test"], progress=False, executor="ray", episode_fn=never)
    assert "\n" not in str(exc.value) and "--resume" in str(exc.value)
    assert RunDirectory(tmp_path / "run").read_records() == []


def test_workers_2_workers_that_never_start_stop_the_run_in_one_line(tmp_path, capsys):
    from eve_gym.eval.evaluate import RunAborted, run_eval

    # the start-up's own limit (--startup-timeout-s) stops the run, the episode limit left at LIMIT_S
    never = HangAtStartUp(str(tmp_path / "never"), always=True)
    cfg = dataclasses.replace(CFG, out=str(tmp_path / "run"), episodes=3, startup_timeout_s=5.0)
    with pytest.raises(RunAborted, match=r"^3 worker processes in a row did not start within the 5 s limit") as e:
        run_eval(cfg, argv=["test"], progress=False, episode_fn=never)
    assert "\n" not in str(e.value) and RunDirectory(tmp_path / "run").read_records() == []


def test_episode_timeout_flag_is_checked(tmp_path):
    from eve_gym.cli.eval import EvalArgs, resolve
    from eve_gym.eval.preflight import ConfigError

    assert resolve(EvalArgs(preset="smoke", episode_timeout_s=30.0, out=str(tmp_path))).episode_timeout_s == 30.0
    with pytest.raises(ConfigError, match="episode_timeout_s.*> 0, got -1"):
        resolve(EvalArgs(preset="smoke", episode_timeout_s=-1.0, out=str(tmp_path)))


def test_ray_max_retries_flag_is_checked_before_any_work(tmp_path):
    from eve_gym.cli.eval import EvalArgs, resolve
    from eve_gym.eval.evaluate import run_eval
    from eve_gym.eval.preflight import ConfigError

    with pytest.raises(ConfigError, match="--ray-max-retries must be >= 0, got -1"):
        resolve(EvalArgs(preset="smoke", ray_max_retries=-1, out=str(tmp_path)))
    out = tmp_path / "run"
    with pytest.raises(ValueError, match="`ray_max_retries` must be >= 0, got -1"):
        run_eval(
            dataclasses.replace(CFG, out=str(out)), argv=["test"], progress=False, executor="ray", ray_max_retries=-1
        )
    assert not out.exists()  # refused before the manifest


def test_startup_timeout_flag_is_checked_and_defaults_to_the_episode_limit(tmp_path):
    from eve_gym.cli.eval import EvalArgs, resolve
    from eve_gym.eval.preflight import ConfigError

    cfg = resolve(EvalArgs(preset="smoke", episode_timeout_s=30.0, out=str(tmp_path)))
    assert (cfg.episode_timeout_s, cfg.startup_timeout_s) == (30.0, None)  # None: the episode's limit
    cfg = resolve(EvalArgs(preset="smoke", startup_timeout_s=90.0, out=str(tmp_path)))
    assert (cfg.episode_timeout_s, cfg.startup_timeout_s) == (None, 90.0)
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(ConfigError, match=f"startup_timeout_s.*> 0, got {bad:g}"):
            resolve(EvalArgs(preset="smoke", startup_timeout_s=bad, out=str(tmp_path)))
