"""Tests for VerifierEnsemble's per-intervention diagnosis log and its way into the episode records."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eve_gym.testing import FakeChunkEnv, ScriptedPolicy
from eve_gym.verifiers.base import VerifierInput, VerifierOutput, abstain
from eve_gym.wrappers import CandidateSampling, ChunkExecution, STACMonitor, VerifierEnsemble, nominal_chunk
from eve_gym.wrappers.verifier_ensemble import intervention_log

H, N_ACT, A, K = 4, 2, 2, 6


class Constant:
    """Answers a constant trajectory labelled ``label``; an oracle-like ``target_fn`` names the phase."""

    uses_candidates = False

    def __init__(self, name, value, *, label="up", abstains=False, target_fn=None):
        self.name, self.value, self.label, self.abstains = name, value, label, abstains
        if target_fn is not None:
            self.target_fn = target_fn

    async def averify(self, inp):
        if self.abstains:
            return abstain(self.name, "abstain")
        return VerifierOutput(self.name, np.full((H, A), self.value, np.float32), choice=1, choice_label=self.label)


def context(env, b, info):
    chunks = info["eve"]["candidates"]["chunks"][b].numpy()
    return VerifierInput("", {}, {}, np.zeros(7), "fake", -np.ones(A), np.ones(A), candidates=chunks,
                         state={"x": float(env.pos[b, 0])}, meta={"env_idx": b})


def stack(verifiers, triggers=("always",), num_envs=1, **kwargs):
    env = ChunkExecution(FakeChunkEnv(num_envs=num_envs), chunk_size=H, n_action_steps=N_ACT)
    env = CandidateSampling(env, ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT), num_candidates=K)
    env = STACMonitor(env, threshold=0.0, n_action_steps=N_ACT, triggers=triggers)
    return VerifierEnsemble(env, verifiers, context_fn=context, **kwargs)


def phase_of(state):
    return np.zeros(3), None, "far" if state["x"] > 0.3 else "near"


def test_log_has_one_entry_per_intervention_with_phase_choices_and_distance():
    env = stack([Constant("a", 0.5, label="left", target_fn=phase_of), Constant("b", 0.5, label="up")])
    _, info = env.reset(seed=0)
    nominal = [nominal_chunk(info)[0].clone()]
    for _ in range(2):
        _, _, _, _, info = env.step(nominal_chunk(info))
        nominal.append(nominal_chunk(info)[0].clone())
    log = intervention_log(env)
    assert [e["replan"] for e in log] == [0, 1, 2]
    assert all(e["phase"] == "far" and e["reference"] for e in log)
    assert log[0]["choice"] == {"a": "left", "b": "up"}
    for e, nom in zip(log, nominal):  # RMS between z (0.5 everywhere) and candidate 0
        assert e["z_nominal"] == pytest.approx(float((nom - 0.5).pow(2).mean().sqrt()), abs=1e-4)
    env.reset(seed=1)
    assert [e["replan"] for e in intervention_log(env)] == [0]


def test_log_records_abstentions_fallbacks_and_no_phase_without_an_oracle():
    env = stack([Constant("a", 0.0, abstains=True), Constant("b", 0.0, abstains=True)])
    env.reset(seed=0)
    (entry,) = intervention_log(env)
    assert entry == {"replan": 0, "phase": None, "choice": {"a": None, "b": None}, "reference": False,
                     "z_nominal": None}


def test_log_is_empty_when_nothing_triggers_and_for_a_stack_without_verifiers():
    env = stack([Constant("a", 0.0)], triggers=("never",))
    _, info = env.reset(seed=0)
    env.step(nominal_chunk(info))
    assert intervention_log(env) == []
    assert intervention_log(env.env) == []  # the monitor below has no log


def test_explicit_phase_fn_wins_and_a_failing_one_gives_none():
    env = stack([Constant("a", 0.0, target_fn=phase_of)], phase_fn=lambda s: "mine")
    env.reset(seed=0)
    assert intervention_log(env)[0]["phase"] == "mine"
    env = stack([Constant("a", 0.0)], phase_fn=lambda s: s["missing"])
    env.reset(seed=0)
    assert intervention_log(env)[0]["phase"] is None


def test_partial_reset_clears_only_the_reset_envs_log():
    env = stack([Constant("a", 0.0)], num_envs=2)
    _, info = env.reset(seed=0)
    env.step(nominal_chunk(info))
    before = intervention_log(env, 0)
    env.reset(options={"env_idx": torch.tensor([1])})
    assert intervention_log(env, 0)[: len(before)] == before and len(before) == 2
    assert [e["replan"] for e in intervention_log(env, 1)] == [0]
    _, _, _, _, info = env.step(nominal_chunk(info))
    assert [e["replan"] for e in intervention_log(env, 0)] == [0, 1, 2]
