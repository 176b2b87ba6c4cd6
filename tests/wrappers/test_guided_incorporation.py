"""Tests for eve_gym.wrappers.GuidedIncorporation: guided / average / override / select, counters, order."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from eve_gym.ops.incorporation import select_nearest
from eve_gym.testing import FakeChunkEnv, ScriptedPolicy
from eve_gym.verifiers.base import VerifierInput, VerifierOutput, abstain
from eve_gym.wrappers import (
    CandidateSampling,
    ChunkExecution,
    GuidedIncorporation,
    STACMonitor,
    VerifierEnsemble,
    nominal_chunk,
)
from tests.helpers import RecordSteps, fake_stack

H, N_ACT, A, K = 4, 2, 2, 6
#: a recognisable reference inside the action bounds: row h is (0.1 h - 0.2, 0.3 - 0.1 h)
REF = np.stack([0.1 * np.arange(H) - 0.2, 0.3 - 0.1 * np.arange(H)], axis=1).astype(np.float32)




class RefVerifier:
    """Answers ``reference`` (H, A) for every env, or abstains."""

    uses_candidates = False

    def __init__(self, reference: np.ndarray = REF, *, name: str = "ref", abstains: bool = False,
                 mask: np.ndarray | None = None) -> None:
        self.name, self.reference, self.abstains, self.mask = name, reference, abstains, mask

    async def averify(self, inp):
        if self.abstains:
            return abstain(self.name, "abstain")
        return VerifierOutput(self.name, self.reference.copy(), mask=self.mask, choice=0)


def ctx(env, b, info):
    return VerifierInput("", {}, {}, np.zeros(7), "fake", -np.ones(A), np.ones(A), meta={"env_idx": b})


def make(method: str = "override", *, verifier=None, policy=None, num_envs: int = 1, n_obs_steps: int = 1,
         **kw):
    policy = policy or ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT, n_obs_steps=n_obs_steps)
    rec = RecordSteps(FakeChunkEnv(num_envs=num_envs))
    env = fake_stack(policy, chunk_size=H, n_action_steps=N_ACT, num_candidates=K, env=rec, n_obs_steps=n_obs_steps,
                     monitor={"threshold": 0.0, "triggers": ("always",)}, verifiers=[verifier or RefVerifier()],
                     context_fn=ctx)
    return GuidedIncorporation(env, policy, method=method, **kw), rec, policy


def inc(info: dict) -> dict:
    return info["eve"]["incorporation"]


def test_guided_incorporation_override_executes_exactly_the_reference():
    env, rec, _ = make("override", num_envs=2)
    _, info = env.reset(seed=0)
    assert inc(info)["applied"].tolist() == [False, False]  # nothing executed yet
    _, _, _, _, info = env.step(nominal_chunk(info))
    ref_rows = torch.as_tensor(REF[:N_ACT]).expand(2, N_ACT, A)
    torch.testing.assert_close(rec.executed(N_ACT), ref_rows, rtol=0, atol=0)
    assert inc(info)["applied"].tolist() == [True, True]
    torch.testing.assert_close(inc(info)["ref_distance"], torch.zeros(2))


def test_guided_incorporation_override_respects_the_reference_mask():
    mask = np.zeros((H, A), bool)
    mask[:, 0] = True
    env, rec, _ = make("override", verifier=RefVerifier(mask=mask))
    _, info = env.reset(seed=0)
    agent = nominal_chunk(info)
    env.step(agent)
    torch.testing.assert_close(rec.executed(N_ACT)[0, :, 0], torch.as_tensor(REF[:N_ACT, 0]), rtol=0, atol=0)
    torch.testing.assert_close(rec.executed(N_ACT)[0, :, 1], agent[0, :N_ACT, 1].clamp(-1, 1), rtol=0, atol=0)


@pytest.mark.parametrize("weight", [0.0, 0.25, 1.0])
def test_guided_incorporation_average_blends_agent_and_reference(weight):
    env, rec, _ = make("average", average_weight=weight)
    _, info = env.reset(seed=0)
    agent = nominal_chunk(info)
    _, _, _, _, info = env.step(agent)
    expected = ((1 - weight) * agent[:, :N_ACT] + weight * torch.as_tensor(REF[:N_ACT])).clamp(-1, 1)
    torch.testing.assert_close(rec.executed(N_ACT), expected, rtol=1e-6, atol=1e-6)
    assert inc(info)["applied"].tolist() == [True]


def test_guided_incorporation_select_executes_the_candidate_nearest_the_reference():
    env, rec, _ = make("select")
    _, info = env.reset(seed=0)
    cands = info["eve"]["candidates"]["chunks"][0].clone()
    env.step(nominal_chunk(info))
    executed = rec.executed(N_ACT)[0]
    matches = [k for k in range(K) if torch.equal(cands[k, :N_ACT].clamp(-1, 1), executed)]
    assert len(matches) == 1
    dists = (cands - torch.as_tensor(REF)).pow(2).mean((1, 2))
    assert matches[0] == int(dists.argmin())


class InRangeObsEnv(gym.Env):
    """B envs whose observation is a fixed state inside the shipped policy's training range.

    The observation does not depend on the action, so two stacks see the same observations whatever
    they execute, and every executed action is echoed into ``info["action"]``.
    """

    def __init__(self, policy, num_envs: int = 2) -> None:
        norm, d = policy.obs_normalizer, policy.config.obs_dim_raw
        u = torch.rand(num_envs, len(policy.obs_keep), generator=torch.Generator().manual_seed(0))
        self.obs = torch.zeros(num_envs, d)
        self.obs[:, policy.obs_keep] = norm.low + (norm.high - norm.low) * u
        self.num_envs, a = num_envs, policy.metadata.action_dim
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (a,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (num_envs, a), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (num_envs, d), np.float32)

    def reset(self, *, seed=None, options=None):
        return self.obs.clone(), {"success": torch.zeros(self.num_envs, dtype=torch.bool)}

    def step(self, action):
        z = torch.zeros(self.num_envs)
        return self.obs.clone(), z, z.bool(), z.bool(), {"success": z.bool(), "action": torch.as_tensor(action).clone()}


@pytest.fixture(scope="module")
def shipped_policy():
    from eve_gym.policies.factory import load_policy

    return load_policy("PickCube-v1-diffusion")


def make_real(policy, *, reference=None, steered: bool = True, **kw):
    """The stack on the real shipped policy; the reference is nominal + 0.3 (clipped) unless given."""
    m = policy.metadata
    rec = RecordSteps(InRangeObsEnv(policy))
    env = ChunkExecution(rec, chunk_size=m.chunk_size, n_action_steps=m.n_action_steps,
                         action_offset=m.action_offset, n_obs_steps=m.n_obs_steps)
    env = STACMonitor(CandidateSampling(env, policy, num_candidates=K), threshold=0.0,
                      n_action_steps=m.n_action_steps, triggers=("always",))
    if not steered:
        return env, rec

    class Shifted:
        name, uses_candidates = "shifted", True

        async def averify(self, inp):
            ref = np.clip(inp.candidates[0] + 0.3, -1, 1) if reference is None else reference
            return VerifierOutput(self.name, ref.astype(np.float32), choice=0)

    def real_ctx(env, b, info):
        c = info["eve"]["candidates"]["chunks"][b].numpy()
        return VerifierInput("", {}, {}, np.zeros(7), m.control_mode, -np.ones(m.action_dim), np.ones(m.action_dim),
                             candidates=c)

    env = VerifierEnsemble(env, [Shifted()], context_fn=real_ctx)
    return GuidedIncorporation(env, policy, method="guided", **kw), rec


def _executed(policy, rec) -> torch.Tensor:
    return rec.executed(policy.metadata.n_action_steps)


def test_guided_incorporation_scale_zero_is_the_unguided_sample_path_of_the_real_policy(shipped_policy):
    """Scale 0 executes exactly ``policy.sample`` from the wrapper's own noise stream, whatever z is."""
    policy, m = shipped_policy, shipped_policy.metadata
    env, rec = make_real(policy, guidance_scale=0.0)
    _, info = env.reset(seed=5)
    hist = env.get_wrapper_attr("obs_history").clone()
    streams = [torch.Generator() for _ in env.generators]
    for stream, g in zip(streams, env.generators):  # each row's stream, wherever its seed comes from
        stream.set_state(g.get_state())
    env.step(nominal_chunk(info))
    expected = torch.cat([policy.sample(hist[i:i + 1], 1, generator=s) for i, s in enumerate(streams)])
    expected = expected[:, 0, m.action_offset:m.action_offset + m.n_action_steps]
    torch.testing.assert_close(_executed(policy, rec), expected, rtol=0, atol=0)
    assert not torch.equal(expected, nominal_chunk(info)[:, m.action_offset:m.action_offset + m.n_action_steps])
    # another reference changes nothing at scale 0; the same reset seed replays the same chunk
    env2, rec2 = make_real(policy, guidance_scale=0.0, reference=np.zeros((m.chunk_size, m.action_dim)))
    _, info2 = env2.reset(seed=5)
    env2.step(nominal_chunk(info2))
    torch.testing.assert_close(_executed(policy, rec2), _executed(policy, rec), rtol=0, atol=0)


def test_guided_incorporation_real_policy_moves_toward_the_reference_as_the_scale_grows(shipped_policy):
    dists = []
    for scale in (0.0, 1.0, 5.0):
        env, _ = make_real(shipped_policy, guidance_scale=scale, guidance_steps=6)
        _, info = env.reset(seed=0)
        _, _, _, _, info = env.step(nominal_chunk(info))
        dists.append(float(inc(info)["ref_distance"].mean()))
    assert dists[0] > dists[1] > dists[2], dists


def test_guided_incorporation_does_not_shift_the_candidate_stream(shipped_policy):
    """Common random numbers: an intervention draws its noise from its own generator, so the next
    candidates equal those of the unsteered stack on the same observations and seed."""
    steered, _ = make_real(shipped_policy, guidance_scale=2.0)
    base, _ = make_real(shipped_policy, steered=False)
    _, info_s = steered.reset(seed=3)
    _, info_b = base.reset(seed=3)
    for _ in range(2):
        *_, info_s = steered.step(nominal_chunk(info_s))
        *_, info_b = base.step(nominal_chunk(info_b))
        assert bool(inc(info_s)["applied"].all())
        torch.testing.assert_close(info_s["eve"]["candidates"]["chunks"], info_b["eve"]["candidates"]["chunks"],
                                   rtol=0, atol=0)


def test_guided_incorporation_guided_needs_a_policy_with_guided_sample():
    class SampleOnly:
        metadata = ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT).metadata

        def sample(self, obs_history, num_samples, *, generator=None, noise=None):
            return torch.zeros(obs_history.shape[0], num_samples, H, A)

    with pytest.raises(TypeError, match="`method='guided'` needs a policy with a denoiser"):
        make("guided", policy=SampleOnly())
    env, _, _ = make("override", policy=SampleOnly())  # the other methods do not need it
    assert env.method == "override"


def test_guided_incorporation_counts_diverged_samples():
    far = np.full((H, A), 2.0, np.float32)  # twice the action bound: normalised |a| = 2
    env, _, _ = make("override", verifier=RefVerifier(far), divergence_threshold=1.5)
    _, info = env.reset(seed=0)
    _, _, _, _, info = env.step(nominal_chunk(info))
    torch.testing.assert_close(inc(info)["max_abs"], torch.tensor([2.0]))
    assert inc(info)["diverged"].tolist() == [True] and inc(info)["num_diverged"].tolist() == [1]
    env, _, _ = make("override", verifier=RefVerifier(far), divergence_threshold=3.0)
    _, info = env.reset(seed=0)
    _, _, _, _, info = env.step(nominal_chunk(info))
    assert inc(info)["diverged"].tolist() == [False] and inc(info)["num_diverged"].tolist() == [0]


@pytest.mark.parametrize("method", ["guided", "average", "override", "select"])
def test_guided_incorporation_without_a_reference_executes_the_agent_chunk(method):
    env, rec, _ = make(method, verifier=RefVerifier(abstains=True))
    _, info = env.reset(seed=0)
    agent = 0.5 * torch.ones(1, H, A)
    _, _, _, _, info = env.step(agent)
    torch.testing.assert_close(rec.executed(N_ACT), agent[:, :N_ACT], rtol=0, atol=0)
    rec_ = inc(info)
    assert rec_["applied"].tolist() == [False] and rec_["num_interventions"].tolist() == [0]
    assert all(torch.isnan(rec_[k]).all() for k in ("ref_distance", "nominal_distance", "max_abs"))


def test_guided_incorporation_num_interventions_counts_and_resets():
    env, _, _ = make("override", num_envs=2)
    _, info = env.reset(seed=0)
    for _ in range(3):
        _, _, _, _, info = env.step(nominal_chunk(info))
    assert inc(info)["num_interventions"].tolist() == [3, 3]
    assert inc(info)["num_interventions"].dtype == torch.long
    _, info = env.reset(options={"env_idx": [1]})
    assert inc(info)["num_interventions"].tolist() == [3, 0]
    _, info = env.reset(seed=1)
    assert inc(info)["num_interventions"].tolist() == [0, 0] and inc(info)["num_diverged"].tolist() == [0, 0]


def test_guided_incorporation_partial_reset_keeps_the_other_envs_pending_reference():
    env, rec, _ = make("override", num_envs=2)
    _, info = env.reset(seed=0)
    _, _, _, _, info = env.step(nominal_chunk(info))  # both envs get a reference for their next chunk
    _, info = env.reset(options={"env_idx": [1]})  # env 1 starts over and is verified again
    _, _, _, _, info = env.step(nominal_chunk(info))
    assert inc(info)["applied"].tolist() == [True, True]
    ref_rows = torch.as_tensor(REF[:N_ACT]).expand(2, N_ACT, A)
    torch.testing.assert_close(rec.executed(N_ACT), ref_rows, rtol=0, atol=0)


def test_guided_incorporation_without_verifier_ensemble_fails_at_construction():
    policy = ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT)
    env = CandidateSampling(ChunkExecution(FakeChunkEnv(), chunk_size=H, n_action_steps=N_ACT), policy,
                            num_candidates=K)
    env = STACMonitor(env, threshold=0.0, n_action_steps=N_ACT)
    with pytest.raises(TypeError, match="GuidedIncorporation must wrap a stack that contains VerifierEns"):
        GuidedIncorporation(env, policy, method="override")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"method": "blend"}, "`method` must be one of .*, got 'blend'"),
        ({"method": "guided", "guidance_scale": -1.0}, "`guidance_scale` must be >= 0, got -1.0"),
        ({"method": "average", "average_weight": 1.5}, r"`average_weight` must be in \[0, 1\], got 1.5"),
    ],
)
def test_guided_incorporation_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make(**kwargs)


def make_held(hold: int, min_gap: int, *, num_envs: int = 1, hold_extend: bool = False):
    """An override stack that asks at most every ``min_gap + 1`` replans and holds answers ``hold`` replans."""
    policy = ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT)
    rec = RecordSteps(FakeChunkEnv(num_envs=num_envs))
    env = ChunkExecution(rec, chunk_size=H, n_action_steps=N_ACT)
    env = STACMonitor(CandidateSampling(env, policy, num_candidates=K), threshold=0.0, n_action_steps=N_ACT,
                      triggers=("always",), min_gap=min_gap)
    env = VerifierEnsemble(env, [RefVerifier()], context_fn=ctx)
    return GuidedIncorporation(env, policy, method="override", hold=hold, hold_extend=hold_extend), rec


def test_guided_incorporation_hold_guides_the_silent_replan_with_the_shifted_answer():
    env, rec = make_held(hold=1, min_gap=1)
    _, info = env.reset(seed=0)
    executed, held, calls = [], [], []
    for _ in range(4):
        _, _, _, _, info = env.step(nominal_chunk(info))
        executed.append(rec.executed(N_ACT)[0].clone())
        held.append(bool(inc(info)["held"][0]))
        calls.append(int(info["eve"]["verifiers"]["num_calls"][0]))
    ref = torch.as_tensor(REF)
    # asked at replans 0 and 2: rows [0, 2) of the answer, then the held rows [2, 4), then a fresh answer
    for i, rows in enumerate([ref[:N_ACT], ref[N_ACT:2 * N_ACT], ref[:N_ACT], ref[N_ACT:2 * N_ACT]]):
        torch.testing.assert_close(executed[i], rows, rtol=0, atol=0)
    assert held == [False, True, False, True]
    assert inc(info)["num_held"].tolist() == [2] and inc(info)["num_interventions"].tolist() == [4]
    assert calls == [1, 2, 2, 3]  # the held replans cost no call


def test_guided_incorporation_hold_expires_when_the_answer_has_no_rows_left():
    env, rec = make_held(hold=3, min_gap=10)  # asked once, at the reset; H = 4 rows, 2 executed per replan
    _, info = env.reset(seed=0)
    agent = 0.5 * torch.ones(1, H, A)
    applied = []
    for _ in range(3):
        _, _, _, _, info = env.step(agent)
        applied.append(bool(inc(info)["applied"][0]))
    assert applied == [True, True, False]  # fresh rows [0, 2), held rows [2, 4), then nothing is left
    torch.testing.assert_close(rec.executed(N_ACT), agent[:, :N_ACT], rtol=0, atol=0)


def test_guided_incorporation_hold_does_not_carry_an_answer_into_a_new_episode():
    env, rec = make_held(hold=1, min_gap=10)
    _, info = env.reset(seed=0)  # answer at the reset's replan
    env.step(nominal_chunk(info))
    _, info = env.reset(seed=1)  # the new episode is asked again at its replan 0 ...
    _, _, _, _, info = env.step(nominal_chunk(info))
    assert not bool(inc(info)["held"][0])
    _, _, _, _, info = env.step(0.5 * torch.ones(1, H, A))  # ... and holds its own answer once
    assert bool(inc(info)["held"][0]) and inc(info)["num_held"].tolist() == [1]


def test_guided_incorporation_without_hold_a_silent_replan_executes_the_agent_chunk():
    env, rec = make_held(hold=0, min_gap=1)
    _, info = env.reset(seed=0)
    env.step(nominal_chunk(info))
    agent = 0.5 * torch.ones(1, H, A)
    _, _, _, _, info = env.step(agent)
    assert inc(info)["applied"].tolist() == [False]
    torch.testing.assert_close(rec.executed(N_ACT), agent[:, :N_ACT], rtol=0, atol=0)


def test_guided_incorporation_rejects_a_negative_hold():
    with pytest.raises(ValueError, match="`hold` must be an int >= 0, got -1"):
        make_held(hold=-1, min_gap=0)


@pytest.mark.parametrize("k", [2, 3, 4])
def test_guided_incorporation_every_kth_replan_schedule_with_its_hold(k):
    """The lower-rate regular schedules (eval.presets every{k}_hold: min_gap = hold = k - 1): one call every k-th
    replan; the held answer guides the replan after it only, since a chunk of H = 4 rows, 2 executed per replan,
    has rows left for one shift (then the policy's own chunk runs until the next answer)."""
    env, rec = make_held(hold=k - 1, min_gap=k - 1)
    _, info = env.reset(seed=0)
    agent = 0.5 * torch.ones(1, H, A)
    calls, applied = [], []
    for _ in range(2 * k):
        _, _, _, _, info = env.step(agent)
        calls.append(int(info["eve"]["verifiers"]["num_calls"][0]))
        applied.append(bool(inc(info)["applied"][0]))
    # asked at replans 0, k, 2k (the call for replan i + 1 is made at the end of step i); the chunk executed at
    # replan i was steered when it was asked (i % k == 0) or holds the answer of the replan before (i % k == 1)
    assert calls == [1 + (i + 1) // k for i in range(2 * k)]
    assert applied == [i % k in (0, 1) for i in range(2 * k)]


@pytest.mark.parametrize("k", [3, 4])
def test_guided_incorporation_extended_hold_guides_every_replan_between_asks(k):
    """``hold_extend``: the held answer keeps its own rows and takes the rows it lacks from the candidate nearest
    it, so it guides all k - 1 replans between asks (the shifted hold alone runs out after one)."""
    env, rec = make_held(hold=k - 1, min_gap=k - 1, hold_extend=True)
    _, info = env.reset(seed=0)
    agent = 0.5 * torch.ones(1, H, A)
    ref = torch.as_tensor(REF)
    calls, applied, held, executed, nearest = [], [], [], [], None
    for i in range(2 * k):
        if i % k == 1:  # the candidates the first held replan extends the answer from
            cands = info["eve"]["candidates"]["chunks"]
            mask = torch.zeros(1, H, A, dtype=torch.bool)
            mask[:, : H - N_ACT] = True
            shifted = torch.zeros(1, H, A)
            shifted[:, : H - N_ACT] = ref[N_ACT:]
            nearest = cands[0, select_nearest(cands, shifted, mask)[0]]
        _, _, _, _, info = env.step(agent)
        calls.append(int(info["eve"]["verifiers"]["num_calls"][0]))
        applied.append(bool(inc(info)["applied"][0]))
        held.append(bool(inc(info)["held"][0]))
        executed.append(rec.executed(N_ACT)[0].clone())
        if i % k == 1:  # the answer's own held rows run first ...
            torch.testing.assert_close(executed[-1], ref[N_ACT:2 * N_ACT], rtol=0, atol=0)
        if i % k == 2:  # ... then the nearest candidate's continuation of them
            torch.testing.assert_close(executed[-1], nearest[N_ACT:2 * N_ACT], rtol=0, atol=0)
    assert calls == [1 + (i + 1) // k for i in range(2 * k)]  # the same calls as the shifted hold
    assert applied == [True] * (2 * k)
    assert held == [i % k != 0 for i in range(2 * k)]


def test_guided_incorporation_extended_hold_keeps_a_primitives_dimensions():
    """An answer that fixes dimension 0 only is extended on dimension 0 only (the mask keeps its dimensions)."""
    mask = np.zeros((H, A), bool)
    mask[:, 0] = True
    policy = ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT)
    rec = RecordSteps(FakeChunkEnv())
    env = STACMonitor(CandidateSampling(ChunkExecution(rec, chunk_size=H, n_action_steps=N_ACT), policy,
                                        num_candidates=K), threshold=0.0, n_action_steps=N_ACT, triggers=("always",),
                      min_gap=2)
    env = GuidedIncorporation(VerifierEnsemble(env, [RefVerifier(mask=mask)], context_fn=ctx), policy,
                              method="override", hold=2, hold_extend=True)
    _, info = env.reset(seed=0)
    agent = 0.5 * torch.ones(1, H, A)
    for _ in range(3):
        _, _, _, _, info = env.step(agent)
    assert bool(inc(info)["held"][0])  # the third replan runs the extended answer ...
    torch.testing.assert_close(rec.executed(N_ACT)[0, :, 1], agent[0, :N_ACT, 1], rtol=0, atol=0)  # ... on dim 0 only
    assert not torch.equal(rec.executed(N_ACT)[0, :, 0], agent[0, :N_ACT, 0])


def test_guided_incorporation_extended_hold_needs_a_hold():
    with pytest.raises(ValueError, match="needs `hold` >= 1"):
        make_held(hold=0, min_gap=0, hold_extend=True)
