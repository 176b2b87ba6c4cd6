"""Tests for eve_gym.verifiers.base: outputs, abstention and the sync `verify` helper."""

from __future__ import annotations

import asyncio
import logging

import numpy as np

from eve_gym.verifiers.base import Verifier, VerifierInput, VerifierOutput, abstain, verify


class EchoVerifier:
    """Answers with the first candidate; records whether its client was closed."""

    name = "echo"
    uses_candidates = True

    def __init__(self) -> None:
        self.client = self
        self.closed = 0

    async def aclose(self) -> None:
        self.closed += 1

    async def averify(self, inp: VerifierInput) -> VerifierOutput:
        await asyncio.sleep(0)
        return VerifierOutput(self.name, inp.candidates[0], choice=0, choice_label="first")


def test_verifier_output_abstained() -> None:
    assert VerifierOutput("pivot", None).abstained
    assert VerifierOutput("pivot", np.zeros((2, 2)), choice=-1).abstained
    assert not VerifierOutput("pivot", np.zeros((2, 2)), choice=0).abstained


def test_abstain_logs_failures(caplog) -> None:
    with caplog.at_level(logging.DEBUG, logger="eve_gym.verifiers.base"):
        out = abstain("pivot", "failed", error="invalid choice 'purple'", raw_reply="purple")
    assert out.abstained and out.raw_reply == "purple" and "invalid choice" in caplog.text


def test_verify_runs_in_fresh_loop_and_closes_client(make_input) -> None:
    verifier = EchoVerifier()
    assert isinstance(verifier, Verifier)
    inp = make_input()
    out = verify(verifier, inp)
    assert out.choice == 0 and np.array_equal(out.trajectory, inp.candidates[0]) and verifier.closed == 1


def test_verify_works_inside_a_running_loop(make_input) -> None:
    verifier = EchoVerifier()

    async def main() -> VerifierOutput:
        return verify(verifier, make_input())

    assert asyncio.run(main()).choice == 0 and verifier.closed == 1
