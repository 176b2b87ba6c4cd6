"""Policy faults: NaN/inf in a sampled or guided chunk is caught, counted and replaced by a safe chunk."""
from __future__ import annotations

import logging

import numpy as np
import torch

from eve_gym.testing import FakeChunkEnv, ScriptedPolicy
from eve_gym.verifiers.base import VerifierInput, VerifierOutput
from eve_gym.wrappers import (
    CandidateSampling,
    ChunkExecution,
    GuidedIncorporation,
    STACMonitor,
    VerifierEnsemble,
    nominal_chunk,
)


class NaNPolicy(ScriptedPolicy):
    """Candidates ``bad`` (indices) are NaN/inf; ``all_bad`` poisons every candidate; guided output NaN."""

    def __init__(self, *, bad=(), all_bad=False, guided_nan=False):
        super().__init__(chunk_size=4, n_action_steps=2)
        self.bad, self.all_bad, self.guided_nan = list(bad), all_bad, guided_nan

    def sample(self, obs_history, num_samples, *, generator=None, noise=None):
        out = super().sample(obs_history, num_samples, generator=generator, noise=noise).clone()
        if self.all_bad:
            out[:] = float("nan")
        for k in self.bad:
            out[:, k, 1, 0] = float("inf") if k % 2 else float("nan")
        return out

    def guided_sample(self, *a, **k):
        out = super().guided_sample(*a, **k)
        if self.guided_nan:
            out.actions[:] = float("nan")
        return out


def _sampling(policy):
    return CandidateSampling(ChunkExecution(FakeChunkEnv(), chunk_size=4, n_action_steps=2), policy,
                             num_candidates=6)


def test_nonfinite_candidates_are_replaced_by_a_finite_one_and_counted(caplog):
    env = _sampling(NaNPolicy(bad=[0, 3]))
    with caplog.at_level(logging.WARNING, logger="eve_gym.wrappers"):
        _, info = env.reset(seed=0)
    cand = info["eve"]["candidates"]
    assert torch.isfinite(cand["chunks"]).all() and torch.isfinite(nominal_chunk(info)).all()
    assert cand["num_nonfinite"].tolist() == [2] and "policy fault" in caplog.text
    torch.testing.assert_close(cand["chunks"][0, 0], cand["chunks"][0, 1])  # the first finite candidate
    _, _, _, _, info = env.step(nominal_chunk(info))
    assert info["eve"]["candidates"]["num_nonfinite"].tolist() == [4]  # counted per episode
    _, info = env.reset(seed=1)
    assert info["eve"]["candidates"]["num_nonfinite"].tolist() == [2]  # zeroed on reset


def test_all_nonfinite_candidates_become_the_safe_action():
    policy = NaNPolicy(all_bad=True)
    env = _sampling(policy)
    _, info = env.reset(seed=0)
    m = policy.metadata
    centre = (torch.tensor(m.action_low) + torch.tensor(m.action_high)) / 2
    assert torch.equal(nominal_chunk(info)[0], centre.expand(4, -1))
    assert info["eve"]["candidates"]["num_nonfinite"].tolist() == [6]
    _, _, _, _, info = env.step(nominal_chunk(info))  # the env runs on
    assert torch.isfinite(info["action"]).all()


def test_a_nonfinite_guided_chunk_falls_back_to_the_nominal_chunk(caplog):
    class Zero:
        name, uses_candidates = "zero", False

        async def averify(self, inp):
            return VerifierOutput("zero", np.zeros((4, 2), np.float32), choice=0)

    def ctx(env, b, info):
        return VerifierInput("", {}, {}, np.zeros(7), "fake", -np.ones(2), np.ones(2))

    policy = NaNPolicy(guided_nan=True)
    env = ChunkExecution(FakeChunkEnv(), chunk_size=4, n_action_steps=2)
    env = STACMonitor(CandidateSampling(env, policy, num_candidates=4), threshold=0.0, n_action_steps=2,
                      triggers=("always",))
    env = GuidedIncorporation(VerifierEnsemble(env, [Zero()], context_fn=ctx), policy, method="guided")
    _, info = env.reset(seed=0)
    nominal = nominal_chunk(info)
    with caplog.at_level(logging.WARNING, logger="eve_gym.wrappers"):
        _, _, _, _, info = env.step(nominal)
    inc = info["eve"]["incorporation"]
    assert inc["num_nonfinite"].tolist() == [1] and inc["applied"].tolist() == [False]
    assert inc["num_interventions"].tolist() == [0] and "policy fault" in caplog.text
    executed = info["action"].reshape(-1)  # the last action of the executed chunk: one of the nominal's rows
    assert any(torch.allclose(executed, nominal[0, t]) for t in range(nominal.shape[1])), (executed, nominal)
