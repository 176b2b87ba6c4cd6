"""make_steered on a real ManiSkill3 env: the canonical stack, its info["eve"], construction order, API."""

from __future__ import annotations

import inspect

import gymnasium as gym
import pytest
import torch
from gymnasium.utils.env_checker import check_reset_options, check_reset_return_type

from eve_gym.keys import CONTRACT
from eve_gym.stack import make_steered
from eve_gym.wrappers import (
    CandidateSampling,
    ChunkExecution,
    EpisodeOutcome,
    GuidedIncorporation,
    STACMonitor,
    VerifierEnsemble,
    nominal_chunk,
)
from tests.helpers import RecordSteps

pytestmark = pytest.mark.sim

K, REPLANS = 8, 3
ENV_ID = "PickCube-v1"




@pytest.fixture(scope="module")
def base_env():
    """One CPU ManiSkill3 env for the module (building one costs seconds; each test resets it)."""
    from eve_gym.envs import make_env

    env = make_env(ENV_ID, control_mode="pd_ee_delta_pos", max_episode_steps=150)
    yield env
    env.close()


@pytest.fixture(scope="module")
def policy():
    """The shipped PickCube checkpoint (tests/policies/test_checkpoints.py requires it to ship)."""
    from eve_gym.policies.factory import load_policy

    return load_policy("PickCube-v1-diffusion").eval()


@pytest.fixture
def oracles():
    from eve_gym.tasks.adapters import TASKS
    from eve_gym.verifiers.oracle import OracleVerifier

    task = TASKS[ENV_ID]
    return task, [OracleVerifier(mode, target_fn=task.oracle) for mode in ("pivot", "primitive")]


def test_make_steered_runs_the_canonical_stack_on_maniskill(base_env, policy, oracles):
    task, verifiers = oracles
    rec = RecordSteps(base_env)
    env = make_steered(rec, policy, verifiers=verifiers, task=task, num_candidates=K, triggers=("always",))
    meta = policy.metadata
    h, a, off, n = meta.chunk_size, meta.action_dim, meta.action_offset, meta.n_action_steps

    # canonical order, innermost first
    order, layer = [], env
    while isinstance(layer, gym.Wrapper) and not isinstance(layer, RecordSteps):
        order.append(type(layer))
        layer = layer.env
    assert order[::-1] == [EpisodeOutcome, ChunkExecution, CandidateSampling, STACMonitor, VerifierEnsemble,
                           GuidedIncorporation]

    _, info = env.reset(seed=0)
    for replan in range(1, REPLANS + 1):
        agent = nominal_chunk(info)
        start = len(rec.actions)
        _, reward, term, trunc, info = env.step(agent)
        eve = info["eve"]
        assert set(CONTRACT) <= set(eve)
        chunks = eve["candidates"]["chunks"]
        assert chunks.shape == (1, K, h, a) and chunks.dtype == torch.float32
        assert eve["verifiers"]["choice"].shape == (1, 2) and eve["verifiers"]["choice"].dtype == torch.long
        assert eve["verifiers"]["reference"].shape == (1, h, a)
        assert eve["verifiers"]["mask"].dtype == torch.bool
        assert eve["stac"]["triggered"].tolist() == [True] and eve["stac"]["_score"].tolist() == [True]
        assert eve["chunk"]["steps"].tolist() == [n] and eve["chunk"]["replan"].tolist() == [replan]
        assert eve["episode"]["episode_len"].tolist() == [n * replan]
        # the verifiers were asked at every replan, the reset included
        assert eve["verifiers"]["num_calls"].tolist() == [2 * (replan + 1)]
        answered = {o.verifier for o in env.get_wrapper_attr("last_outputs")[0]}
        assert answered == {"oracle-pivot", "oracle-primitive"}
        has_ref = eve["verifiers"]["_reference"]
        ref, mask = eve["verifiers"]["reference"], eve["verifiers"]["mask"]
        assert torch.isfinite(ref[has_ref][mask[has_ref]]).all()
        # the chunk just executed was replaced (a guided re-sample); that guidance, not re-sampling, moves it
        # toward the reference is test_claims.py::test_guided_steering_differs_from_resampling_at_scale_zero_...
        inc = eve["incorporation"]
        assert inc["applied"].tolist() == [True] and inc["num_interventions"].tolist() == [replan]
        executed = torch.stack(rec.actions[start:], dim=1)
        assert executed.shape == (1, n, a)
        assert not torch.allclose(executed, agent[:, off:off + n])
        assert float(inc["nominal_distance"][0]) > 0 and torch.isfinite(inc["ref_distance"]).all()
        assert reward.shape == (1,) and term.dtype == torch.bool and trunc.dtype == torch.bool


def test_make_steered_without_verifiers_is_the_unsteered_monitor(base_env, policy):
    env = make_steered(base_env, policy, num_candidates=4, triggers=("never",))
    assert isinstance(env, STACMonitor)
    _, info = env.reset(seed=0)
    _, _, _, _, info = env.step(nominal_chunk(info))
    assert "verifiers" not in info["eve"] and bool(info["eve"]["stac"]["_score"][0])


def test_make_steered_seeded_reset_replays_observation_and_candidates(base_env, policy):
    # gymnasium's check_reset_seed_determinism does not apply: ManiSkill seeds its own RNGs and never
    # calls gym.Env.reset(seed=...), so `np_random` is unset; this is the same check, done by hand.
    env = make_steered(base_env, policy, num_candidates=4, triggers=("never",), seed=3)
    obs1, info1 = env.reset(seed=7)
    c1 = info1["eve"]["candidates"]["chunks"].clone()
    env.reset(seed=8)
    obs2, info2 = env.reset(seed=7)
    torch.testing.assert_close(obs2, obs1, rtol=0, atol=0)
    torch.testing.assert_close(info2["eve"]["candidates"]["chunks"], c1, rtol=0, atol=0)


@pytest.mark.filterwarnings("ignore:.*Casting input x to numpy array")  # the torch obs, by design
def test_make_steered_follows_gymnasiums_api_where_it_applies(base_env, policy, oracles):
    # NOTE: gymnasium.utils.env_checker.check_env does not apply to this stack: it fails on the raw
    # ManiSkill env already (ManiSkill never calls gym.Env.reset(seed=...)), and its step checks
    # expect python/numpy scalars where a batched torch env returns (B,) tensors (Box.contains
    # casts with a warning; bool() of a (B,) tensor raises). Checked here: the checks that do apply
    # (reset with options, the reset return type) and, by hand, the signatures and return types.
    task, verifiers = oracles
    env = make_steered(base_env, policy, verifiers=verifiers, task=task, num_candidates=4,
                       triggers=("always",))
    check_reset_options(env)
    check_reset_return_type(env)
    sig = inspect.signature(env.reset).parameters
    assert sig["seed"].kind is inspect.Parameter.KEYWORD_ONLY and sig["seed"].default is None
    assert sig["options"].kind is inspect.Parameter.KEYWORD_ONLY and sig["options"].default is None
    meta = policy.metadata
    obs, info = env.reset(seed=0)
    assert isinstance(info, dict) and torch.is_tensor(obs) and obs.shape == env.observation_space.shape
    assert env.observation_space.contains(obs.numpy())
    assert env.action_space.shape == (1, meta.chunk_size, meta.action_dim)
    chunk = nominal_chunk(info)
    assert env.action_space.contains(chunk.clamp(-1, 1).numpy())
    result = env.step(chunk)
    assert isinstance(result, tuple) and len(result) == 5
    obs2, reward, term, trunc, info = result
    assert env.observation_space.contains(obs2.numpy()) and isinstance(info, dict)
    assert reward.shape == (1,) and reward.dtype == torch.float32
    assert term.shape == trunc.shape == (1,) and term.dtype == trunc.dtype == torch.bool
    # returned data is not reused: mutating what step returned does not reach the wrappers' state
    history = env.get_wrapper_attr("obs_history").clone()
    obs2 += 1.0
    torch.testing.assert_close(env.get_wrapper_attr("obs_history"), history, rtol=0, atol=0)


def test_make_steered_misordered_hand_built_stacks_fail_at_construction(base_env, policy):
    meta = policy.metadata
    with pytest.raises(TypeError, match="must wrap a stack that contains ChunkExecution"):
        CandidateSampling(EpisodeOutcome(base_env), policy, num_candidates=4)
    chunked = ChunkExecution(base_env, chunk_size=meta.chunk_size, n_action_steps=meta.n_action_steps,
                             action_offset=meta.action_offset, n_obs_steps=meta.n_obs_steps)
    with pytest.raises(TypeError, match="must wrap a stack that contains CandidateSampling"):
        STACMonitor(chunked, threshold=0.1, n_action_steps=meta.n_action_steps)
    sampled = CandidateSampling(chunked, policy, num_candidates=4)
    verifier = type("Named", (), {"name": "v", "uses_candidates": False})()
    with pytest.raises(TypeError, match="must wrap a stack that contains STACMonitor"):
        VerifierEnsemble(sampled, [verifier], context_fn=lambda *args: None)
    with pytest.raises(TypeError, match="must wrap a stack that contains VerifierEnsemble"):
        GuidedIncorporation(STACMonitor(sampled, threshold=0.1, n_action_steps=meta.n_action_steps), policy)


def test_make_steered_needs_a_task_adapter_for_an_unknown_env(policy):
    from eve_gym.testing import FakeChunkEnv

    with pytest.raises(ValueError, match="no task adapter for this env: pass `task=`"):
        make_steered(FakeChunkEnv(), policy, verifiers=[object()])


def test_make_steered_defaults_to_the_recommended_schedule(base_env, policy, oracles):
    """No `triggers`: ask at replans 0, 2, 4 (every other one), each answer held one replan (RECOMMENDED_SCHEDULE);
    `triggers=("always",)` alone still asks at every replan with no hold."""
    from eve_gym.stack import RECOMMENDED_SCHEDULE

    task, verifiers = oracles
    assert RECOMMENDED_SCHEDULE == {"triggers": ("always",), "min_gap": 1, "hold": 1}
    for kwargs, fired, hold in (({}, [True, False, True], 1), ({"triggers": ("always",)}, [True, True, True], 0)):
        env = make_steered(base_env, policy, verifiers=verifiers[:1], task=task, num_candidates=4, **kwargs)
        assert env.get_wrapper_attr("hold") == hold and env.get_wrapper_attr("min_gap") == hold
        _, info = env.reset(seed=0)  # info of reset and of each step: the decision for the chunk to execute next
        seen, held = [], []
        for i in range(3):
            seen.append(bool(info["eve"]["stac"]["triggered"][0]))
            held.append(bool(info["eve"]["incorporation"]["applied"][0]))
            if i < 2:
                _, _, _, _, info = env.step(nominal_chunk(info))
        assert seen == fired, kwargs
        assert held[1:] == [True, True], kwargs  # with the hold the silent replan is still guided
    with pytest.raises(ValueError, match="disagree"):
        make_steered(base_env, policy, verifiers=verifiers[:1], task=task, num_candidates=4, min_gap=1,
                     trigger_options={"min_gap": 2})


def test_make_steered_steers_at_the_policys_own_scale_unless_given(base_env, policy, oracles):
    """No `guidance_scale`: the policy's card's (2 for the diffusion checkpoint, 7.5 for the flow one, issue 37)."""
    from eve_gym.policies.factory import load_policy

    task, verifiers = oracles
    flow = load_policy("PickCube-v1-flow").eval()
    for p, want in ((policy, 2.0), (flow, 7.5)):
        env = make_steered(base_env, p, verifiers=verifiers[:1], task=task, num_candidates=4)
        assert env.get_wrapper_attr("guidance_scale") == want
        env = make_steered(base_env, p, verifiers=verifiers[:1], task=task, num_candidates=4, guidance_scale=0.5)
        assert env.get_wrapper_attr("guidance_scale") == 0.5
