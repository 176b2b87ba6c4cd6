"""Seeding: every random draw of an episode is a function of its seed, not of the episodes before it.

The randomized oracle arm (``always_err0.5``: the oracle answers at random half of the time) on a
task with seeded action noise gives the same records, field for field apart from the timings,
whether it runs unsharded, in two shards joined by ``eve-eval merge``, or on ``--workers 2``.
Before the fix the oracle's generator was seeded once per worker with the run seed, so shard 1
(episode 1 first) and the unsharded run (episode 1 after episode 0) drew different errors.
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from eve_gym.eval.config import EvalConfig
from eve_gym.eval.presets import ARMS
from eve_gym.runs import RunDirectory, record_key
from eve_gym.seeding import Reseedable, derive_seed, episode_seed, numpy_generator, reseed_all
from eve_gym.verifiers.base import VerifierInput, verify
from eve_gym.verifiers.oracle import OracleVerifier
from tests.helpers import fake_stack

TIMINGS = ("latency", "wall_s")


def _oracle_input(n: int = 5) -> VerifierInput:
    paths = np.stack([np.linspace([0, 0, 0], [0, 0, 0.02 * (i + 1)], 4) for i in range(n)])
    cands = np.random.default_rng(0).normal(size=(n, 4, 4)).astype(np.float32)
    return VerifierInput("", {}, {}, np.zeros(7), "pd_ee_delta_pos", -np.ones(4), np.ones(4),
                         candidates=cands, paths=paths, state={})


def _choices(oracle: OracleVerifier, calls: int = 40) -> list[int]:
    inp = _oracle_input()
    return [verify(oracle, inp).choice for _ in range(calls)]


def _target(state):
    return np.array([0.0, 0.0, 0.1]), None, "carry"


def test_oracle_errors_are_a_function_of_the_reseed_alone():
    oracle = OracleVerifier("pivot", target_fn=_target, num_paths=5, error_rate=0.5, seed=123)
    oracle.reseed(1001)
    first = _choices(oracle)
    _choices(oracle)  # another episode in the same process ...
    oracle.reseed(1001)
    assert _choices(oracle) == first  # ... does not change the draws of episode 1001
    fresh = OracleVerifier("pivot", target_fn=_target, num_paths=5, error_rate=0.5, seed=999)
    fresh.reseed(1001)
    assert _choices(fresh) == first  # nor does the construction seed
    fresh.reseed(1002)
    assert _choices(fresh) != first  # another episode draws other errors
    assert len(set(first)) > 1  # the errors happen (error-free, the oracle always picks one path)


def test_verifier_ensemble_reset_reseeds_its_verifiers():
    from eve_gym.testing import ScriptedPolicy
    from eve_gym.wrappers import nominal_chunk

    def ctx(env, b, info):
        inp = _oracle_input()
        c = info["eve"]["candidates"]["chunks"][b].numpy()
        return dataclasses.replace(inp, candidates=c, paths=np.repeat(inp.paths[:1], len(c), 0)
                                   + np.arange(len(c))[:, None, None] * 0.01)

    def episode(env, seed):
        _, info = env.reset(seed=seed)
        out = [info["eve"]["verifiers"]["choice"].tolist()]
        for _ in range(6):
            *_, info = env.step(nominal_chunk(info))
            out.append(info["eve"]["verifiers"]["choice"].tolist())
        return out

    def stack():
        p = ScriptedPolicy(chunk_size=4, n_action_steps=2)
        oracle = OracleVerifier("pivot", target_fn=_target, num_paths=6, error_rate=0.5)
        return fake_stack(p, chunk_size=4, n_action_steps=2, num_candidates=6,
                          monitor={"threshold": 0.0, "triggers": ("always",)}, verifiers=[oracle], context_fn=ctx)

    reused = stack()
    episode(reused, 7)
    assert episode(reused, 8) == episode(stack(), 8)


def test_seed_helpers():
    assert derive_seed(5, "a") == derive_seed(np.array([5]), "a") != derive_seed(5, "b")
    assert derive_seed(5, "a") != derive_seed(6, "a") and 0 <= derive_seed(5, "a") < 2**63
    assert numpy_generator(5, "a").random() == numpy_generator(5, "a").random()
    assert episode_seed(np.int64(4)) == 4
    with pytest.raises(TypeError, match="seed"):
        episode_seed(1.5)
    with pytest.raises(ValueError, match="seed"):
        derive_seed(-1, "a")

    class R:
        def reseed(self, seed):
            self.seed = seed

    r = R()
    assert reseed_all([r, object()], np.array([9])) == 1 and r.seed == 9


def _records(out) -> dict:
    """``(arm, task, episode) -> record`` without the timings, as canonical JSON (NaN included)."""
    recs = RunDirectory(out).read_records()
    return {record_key(r): json.dumps({k: v for k, v in r.items() if k not in TIMINGS}, sort_keys=True)
            for r in recs}


@pytest.mark.sim
@pytest.mark.slow
def test_randomized_arm_is_identical_unsharded_sharded_and_on_two_workers(tmp_path):
    from eve_gym.cli.eval import main, run_eval

    cfg = EvalConfig(tasks=("PickCube-v1@qpos0.1+anoise0.1",), arms=(ARMS["always_err0.5"],), episodes=3,
                     num_candidates=8, workers=1, audit=False, max_episode_steps=24, out=str(tmp_path / "full"))

    def run(name, **kw):
        run_eval(dataclasses.replace(cfg, out=str(tmp_path / name), **kw), argv=["test"], progress=False)
        return tmp_path / name

    full = _records(run("full"))
    s0, s1 = run("s0", shard_id=0, num_shards=2), run("s1", shard_id=1, num_shards=2)
    main(["merge", str(s0), str(s1), "--out", str(tmp_path / "merged")])
    merged = _records(tmp_path / "merged")
    workers = _records(run("w2", workers=2))
    assert len(full) == 3 and all('"error": null' in r for r in full.values())
    assert sum(json.loads(r)["verifier_calls"] for r in full.values()) > 0
    assert _differences(full, merged) == []
    assert _differences(full, workers) == []


def _differences(a: dict, b: dict) -> list[str]:
    """``key: field a != b`` for every field that differs (readable on failure)."""
    out = [f"{k}: missing" for k in set(a) ^ set(b)]
    for k in sorted(set(a) & set(b)):
        ra, rb = json.loads(a[k]), json.loads(b[k])
        out += [f"{k[2]}: {f} {ra.get(f)!r} != {rb.get(f)!r}" for f in sorted(set(ra) | set(rb))
                if json.dumps(ra.get(f)) != json.dumps(rb.get(f))]
    return out


@pytest.mark.parametrize("kind", ["pivot", "primitive"])
def test_vlm_verifiers_noise_streams_are_reseeded_per_episode(kind):
    """The VLM verifiers' perturbation noise (Pivot's drawn points, Primitive's nudges) is per episode."""
    from eve_gym.verifiers.pivot import PivotVerifier
    from eve_gym.verifiers.primitive import PrimitiveVerifier

    def draws(v, seed):
        v.reseed(seed)
        return v._rng.normal(size=4).tolist()

    v = PivotVerifier(object(), seed=1) if kind == "pivot" else PrimitiveVerifier(object(), seed=1)
    first = draws(v, 1000)
    v._rng.normal(size=100)  # another episode's draws
    assert draws(v, 1000) == first and draws(v, 1001) != first
    other = PivotVerifier(object(), seed=2) if kind == "pivot" else PrimitiveVerifier(object(), seed=2)
    assert draws(other, 1000) == first  # the construction seed does not matter once reset reseeds
    assert isinstance(v, Reseedable)  # so VerifierEnsemble.reset reseeds it
