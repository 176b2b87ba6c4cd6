"""Tests for eve_gym.wrappers.VerifierEnsemble: aggregation, abstentions, failures, concurrency, real VLM."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
import torch

from eve_gym.ops.selection import select_diverse
from eve_gym.testing import FakeChunkEnv, ScriptedPolicy
from eve_gym.verifiers.base import VerifierInput, VerifierOutput, abstain
from eve_gym.verifiers.client import VLMClient
from eve_gym.verifiers.pivot import PivotVerifier
from eve_gym.wrappers import CandidateSampling, ChunkExecution, VerifierEnsemble, nominal_chunk
from tests.helpers import fake_stack

H, N_ACT, A, K = 4, 2, 2, 6




class FakeVerifier:
    """Answers a constant (H, A) trajectory, or abstains / raises / sleeps / misbehaves on request."""

    uses_candidates = False

    def __init__(self, name: str, value: float = 0.0, *, mode: str = "answer", delay_s: float = 0.0,
                 mask: np.ndarray | None = None, shape: tuple[int, int] = (H, A), probe: dict | None = None) -> None:
        self.name, self.value, self.mode, self.delay_s = name, value, mode, delay_s
        self.mask, self.shape = mask, shape
        self.asked: list[int] = []
        self.answered: list[int] = []
        #: shared by several fakes: calls in flight now and at most (concurrency without a clock)
        self.probe = probe if probe is not None else {"now": 0, "max": 0}

    async def averify(self, inp: VerifierInput) -> VerifierOutput:
        self.asked.append(inp.meta["env_idx"])
        self.probe["now"] += 1
        self.probe["max"] = max(self.probe["max"], self.probe["now"])
        try:
            if self.delay_s:
                await asyncio.sleep(self.delay_s)
        finally:
            self.probe["now"] -= 1
        self.answered.append(inp.meta["env_idx"])
        if self.mode == "raise":
            raise RuntimeError("verifier exploded")
        if self.mode == "abstain":
            return abstain(self.name, "abstain")
        if self.mode == "none":
            return None  # type: ignore[return-value]
        trajectory = np.full(self.shape, self.value, np.float32)
        return VerifierOutput(self.name, trajectory, mask=self.mask, choice=0)


def context(env, b: int, info: dict) -> VerifierInput:
    chunks = info["eve"]["candidates"]["chunks"][b].numpy()
    return VerifierInput("reach the origin", {}, {}, np.zeros(7), "fake", -np.ones(A), np.ones(A),
                         candidates=chunks, meta={"env_idx": b})


def make(verifiers, *, num_envs: int = 1, context_fn=context, triggers=("always",), progress_fn=None,
         **kw) -> VerifierEnsemble:
    monitor = {"threshold": 0.0, "triggers": triggers, "progress_fn": progress_fn, "progress_window": 1}
    return fake_stack(ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT), chunk_size=H, n_action_steps=N_ACT,
                      num_candidates=K, num_envs=num_envs, monitor=monitor, verifiers=verifiers,
                      context_fn=context_fn, **kw)


def ver(info: dict) -> dict:
    return info["eve"]["verifiers"]


def test_verifier_ensemble_reference_is_the_weighted_mean_of_the_answers():
    vs = [FakeVerifier("a", 1.0), FakeVerifier("b", 3.0), FakeVerifier("c", 5.0)]
    _, info = make(vs, weights={"a": 1.0, "b": 3.0, "c": 2.0}).reset(seed=0)
    v = ver(info)
    torch.testing.assert_close(v["reference"], torch.full((1, H, A), (1 + 9 + 10) / 6))
    assert v["_reference"].tolist() == [True] and v["fallback"].tolist() == [False]
    assert v["mask"].all() and v["choice"].tolist() == [[0, 0, 0]]
    assert v["num_calls"].tolist() == [3] and v["num_abstentions"].tolist() == [0]


def test_verifier_ensemble_abstentions_drop_out_and_weights_renormalise():
    vs = [FakeVerifier("a", 1.0), FakeVerifier("b", 3.0), FakeVerifier("c", 5.0, mode="abstain")]
    _, info = make(vs, weights={"a": 1.0, "b": 3.0, "c": 2.0}).reset(seed=0)
    v = ver(info)
    torch.testing.assert_close(v["reference"], torch.full((1, H, A), (1 * 1 + 3 * 3) / 4))
    assert v["choice"].tolist() == [[0, 0, -1]]
    assert v["num_abstentions"].tolist() == [1] and v["fallback"].tolist() == [False]


def test_verifier_ensemble_a_partial_mask_defines_only_its_entries():
    mask = np.zeros((H, A), bool)
    mask[:, 0] = True
    _, info = make([FakeVerifier("prim", 0.5, mask=mask)]).reset(seed=0)
    v = ver(info)
    assert v["mask"][0].tolist() == mask.tolist()
    torch.testing.assert_close(v["reference"][0, :, 0], torch.full((H,), 0.5))


def test_verifier_ensemble_all_abstain_means_no_reference_and_a_counted_fallback():
    env = make([FakeVerifier("a", mode="abstain"), FakeVerifier("b", mode="abstain")])
    _, info = env.reset(seed=0)
    v = ver(info)
    assert v["_reference"].tolist() == [False] and v["fallback"].tolist() == [True]
    assert torch.isnan(v["reference"]).all() and not v["mask"].any()
    assert v["choice"].tolist() == [[-1, -1]] and v["num_fallbacks"].tolist() == [1]
    _, _, _, _, info = env.step(nominal_chunk(info))
    assert ver(info)["num_fallbacks"].tolist() == [2] and ver(info)["num_abstentions"].tolist() == [4]


def test_verifier_ensemble_a_raising_verifier_is_a_counted_abstention():
    env = make([FakeVerifier("ok", 0.25), FakeVerifier("bad", mode="raise")])
    _, info = env.reset(seed=0)
    v = ver(info)
    assert v["choice"].tolist() == [[0, -1]] and v["num_abstentions"].tolist() == [1]
    torch.testing.assert_close(v["reference"], torch.full((1, H, A), 0.25))
    bad = env.last_outputs[0][1]
    assert bad.abstained and bad.parse_status == "error" and "RuntimeError: verifier exploded" in bad.error


def test_verifier_ensemble_a_hanging_verifier_times_out_as_an_abstention():
    slow = FakeVerifier("slow", 1.0, delay_s=30.0)
    env = make([slow], timeout_s=0.2)
    _, info = env.reset(seed=0)
    assert slow.asked == [0] and slow.answered == []  # asked, then cancelled: the 30 s answer was not awaited
    v = ver(info)
    assert v["fallback"].tolist() == [True] and v["num_abstentions"].tolist() == [1]
    assert "timed out after 0.2 s" in env.last_outputs[0][0].error


def test_verifier_ensemble_a_raising_context_fn_is_an_abstention():
    def broken(env, b, info):
        raise KeyError("camera 'hand_camera' missing")

    vs = [FakeVerifier("a", 1.0), FakeVerifier("b", 2.0)]
    env = make(vs, context_fn=broken)
    _, info = env.reset(seed=0)
    v = ver(info)
    assert v["fallback"].tolist() == [True] and v["num_calls"].tolist() == [2]
    assert v["num_abstentions"].tolist() == [2] and vs[0].asked == []
    assert "no verifier input: KeyError" in env.last_outputs[0][0].error


@pytest.mark.parametrize("mode", ["none", "wrong_shape"])
def test_verifier_ensemble_a_malformed_answer_is_an_abstention_not_a_crash(mode):
    bad = FakeVerifier("bad", 1.0, mode="none") if mode == "none" else \
        FakeVerifier("bad", 1.0, shape=(H + 1, A))
    env = make([bad])
    _, info = env.reset(seed=0)
    v = ver(info)
    assert v["_reference"].tolist() == [False] and v["fallback"].tolist() == [True]
    assert v["num_fallbacks"].tolist() == [1]


def test_verifier_ensemble_asks_only_the_triggered_envs():
    progress = lambda env: torch.stack([env.t[0].float(), torch.tensor(0.0)])  # noqa: E731 - env 1 stalls
    vs = [FakeVerifier("a", 1.0)]
    env = make(vs, num_envs=2, triggers=("progress",), progress_fn=progress)
    _, info = env.reset(seed=0)
    assert vs[0].asked == [] and ver(info)["num_calls"].tolist() == [0, 0]
    _, _, _, _, info = env.step(nominal_chunk(info))
    assert info["eve"]["stac"]["triggered"].tolist() == [False, True]
    v = ver(info)
    assert vs[0].asked == [1] and v["num_calls"].tolist() == [0, 1]
    assert v["_reference"].tolist() == [False, True] and v["fallback"].tolist() == [False, False]
    assert v["choice"].tolist() == [[-1], [0]] and torch.isnan(v["reference"][0]).all()


def test_verifier_ensemble_queries_verifiers_and_envs_concurrently():
    probe = {"now": 0, "max": 0}
    vs = [FakeVerifier("a", 1.0, delay_s=0.05, probe=probe), FakeVerifier("b", 2.0, delay_s=0.05, probe=probe)]
    env = make(vs, num_envs=2)
    _, info = env.reset(seed=0)
    assert ver(info)["num_calls"].tolist() == [2, 2]
    assert probe["max"] == 4  # all 2 verifiers x 2 envs in flight at once (serial calls would give 1)
    assert probe["now"] == 0 and sorted(vs[0].answered) == sorted(vs[1].answered) == [0, 1]


def test_verifier_ensemble_counters_reset_fully_and_partially():
    env = make([FakeVerifier("a", mode="abstain")], num_envs=2)
    _, info = env.reset(seed=0)
    for _ in range(2):
        _, _, _, _, info = env.step(nominal_chunk(info))
    assert ver(info)["num_calls"].tolist() == [3, 3] and ver(info)["num_fallbacks"].tolist() == [3, 3]
    _, info = env.reset(options={"env_idx": [0]})
    assert ver(info)["num_calls"].tolist() == [1, 3]  # env 0 restarted and was asked at its first replan
    assert ver(info)["num_fallbacks"].tolist() == [1, 3]
    _, info = env.reset(seed=0)
    assert ver(info)["num_calls"].tolist() == [1, 1]


def test_verifier_ensemble_records_every_output_in_the_audit():
    class Audit:
        def __init__(self):
            self.records = []

        def record(self, out, meta):
            self.records.append((out.verifier, meta["env_idx"]))

    audit = Audit()
    make([FakeVerifier("a", 1.0), FakeVerifier("b", mode="raise")], num_envs=2, audit=audit).reset(seed=0)
    assert sorted(audit.records) == [("a", 0), ("a", 1), ("b", 0), ("b", 1)]


def test_verifier_ensemble_without_stac_monitor_fails_at_construction():
    env = CandidateSampling(ChunkExecution(FakeChunkEnv(), chunk_size=H, n_action_steps=N_ACT),
                            ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT), num_candidates=K)
    with pytest.raises(TypeError, match="VerifierEnsemble must wrap a stack that contains STACMonitor"):
        VerifierEnsemble(env, [FakeVerifier("a")], context_fn=context)


def test_verifier_ensemble_finds_the_stac_monitor_by_type_not_by_an_attribute_name():
    import gymnasium as gym

    class Thresholded(gym.Wrapper):  # has the attribute STACMonitor has, is not one
        threshold = 0.0

    env = CandidateSampling(ChunkExecution(FakeChunkEnv(), chunk_size=H, n_action_steps=N_ACT),
                            ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT), num_candidates=K)
    with pytest.raises(TypeError, match="contains STACMonitor"):
        VerifierEnsemble(Thresholded(env), [FakeVerifier("a")], context_fn=context)
    VerifierEnsemble(gym.Wrapper(make([FakeVerifier("a")]).env), [FakeVerifier("b")], context_fn=context)


@pytest.mark.parametrize(
    ("verifiers", "kwargs", "match"),
    [
        ([], {}, "`verifiers` must name at least one verifier"),
        ([FakeVerifier("a"), FakeVerifier("a")], {}, r"verifier names must be unique, got \['a', 'a'\]"),
        ([FakeVerifier("a"), FakeVerifier("b")], {"weights": {"a": 1.0}},
         r"`weights` has no entry for \['b'\]"),
        ([FakeVerifier("a")], {"timeout_s": 0}, "`timeout_s` must be > 0, got 0"),
    ],
)
def test_verifier_ensemble_rejects_bad_arguments(verifiers, kwargs, match):
    with pytest.raises(ValueError, match=match):
        make(verifiers, **kwargs)


# ---------------------------------------------------------------------- the real loopback VLM server
def vlm_context(make_input):
    """A context_fn that gives Pivot the real candidates, decoded by a fake 4 cm-per-unit controller."""

    def ctx(env, b, info):
        cands = info["eve"]["candidates"]["chunks"][b].numpy()
        tcp = np.array([0.0, 0.0, 0.2])
        steps = np.concatenate([cands, np.zeros(cands.shape[:2] + (1,), np.float32)], axis=-1) * 0.04
        paths = np.concatenate([np.tile(tcp, (len(cands), 1, 1)), tcp + np.cumsum(steps, axis=1)], axis=1)
        return make_input(candidates=cands, paths=paths.astype(np.float32),
                          action_low=-np.ones(A, np.float32), action_high=np.ones(A, np.float32),
                          meta={"env_idx": b})

    return ctx


def pivot(server, **kw) -> PivotVerifier:
    client = VLMClient(server.base_url, "scripted-vlm", image_size=56, max_retries=0, **kw)
    return PivotVerifier(client, num_paths=5)


@pytest.mark.vlm
def test_verifier_ensemble_with_pivot_over_http_uses_the_chosen_candidate(make_server, make_input):
    server = make_server(replies=["valid"])
    env = make([pivot(server)], context_fn=vlm_context(make_input))
    _, info = env.reset(seed=0)
    v, chunks = ver(info), info["eve"]["candidates"]["chunks"]
    expected = int(select_diverse(chunks[0].numpy(), 5)[0])  # the schema's first colour, "blue"
    assert v["choice"].tolist() == [[expected]] and v["_reference"].tolist() == [True]
    torch.testing.assert_close(v["reference"][0], chunks[0, expected], rtol=0, atol=0)
    assert len(server.requests) == 1 and env.last_outputs[0][0].choice_label == "blue"


@pytest.mark.vlm
@pytest.mark.parametrize("behaviour", ["malformed", "http500", "hang", "invalid_choice"])
def test_verifier_ensemble_with_pivot_over_http_failures_are_counted_fallbacks(make_server, make_input,
                                                                               behaviour):
    server = make_server(replies=[behaviour], hang_s=5.0)
    env = make([pivot(server, timeout_s=0.3)], context_fn=vlm_context(make_input))
    _, info = env.reset(seed=0)
    v = ver(info)
    assert v["_reference"].tolist() == [False] and v["fallback"].tolist() == [True]
    assert v["choice"].tolist() == [[-1]] and v["num_abstentions"].tolist() == [1]
    assert v["num_fallbacks"].tolist() == [1]
    assert env.last_outputs[0][0].parse_status in ("failed", "error")
    _, _, _, _, info = env.step(nominal_chunk(info))  # and the episode goes on
    assert ver(info)["num_fallbacks"].tolist() == [2]


@pytest.mark.vlm
def test_verifier_ensemble_a_failing_vlm_drops_out_of_the_ensemble(make_server, make_input):
    server = make_server(replies=["http500"])
    env = make([pivot(server), FakeVerifier("primitive", 0.5)], context_fn=vlm_context(make_input),
               weights={"pivot": 1.0, "primitive": 1.0})
    _, info = env.reset(seed=0)
    v = ver(info)
    assert v["choice"].tolist() == [[-1, 0]] and v["fallback"].tolist() == [False]
    torch.testing.assert_close(v["reference"], torch.full((1, H, A), 0.5))
