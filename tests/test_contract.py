"""The info["eve"] contract: every key a real stack writes is declared, typed and documented by its writer."""

from __future__ import annotations

import importlib
import inspect
import re

import gymnasium as gym
import numpy as np
import pytest
import torch

import eve_gym.keys as keys
import eve_gym.wrappers as wrappers
from eve_gym.keys import CONTRACT, TIMING, claim
from eve_gym.testing import FakeChunkEnv, ScriptedPolicy
from eve_gym.verifiers.base import VerifierInput, VerifierOutput
from eve_gym.wrappers import (
    CandidateSampling,
    ChunkExecution,
    EpisodeOutcome,
    GuidedIncorporation,
    STACMonitor,
    VerifierEnsemble,
    nominal_chunk,
)

B, H, N_ACT, A, K = 2, 4, 2, 2, 4

#: dtype family of every declared leaf; "list" = a list of B python values (episode end only).
FAMILY: dict[str, dict[str, str]] = {
    keys.CHUNK: {"steps": "long", "replan": "long", "obs_history": "float", "idle": "bool"},
    keys.EPISODE: {"success_once": "bool", "success_at_end": "bool", "done": "bool", "return": "float",
                   "episode_len": "long", "failure_mode": "long", "_failure_mode": "bool",
                   "cumulative_force": "float", "labels": "list", "events": "list"},
    keys.CANDIDATES: {"chunks": "float", "nominal": "long", "num_nonfinite": "long"},
    keys.STAC: {"score": "float", "_score": "bool", "cumulative": "float", "triggered": "bool",
                "num_triggers": "long", "max_score": "float", "dispersion": "float", "ace": "float",
                "novelty": "float"},
    keys.VERIFIERS: {"choice": "long", "reference": "float", "mask": "bool", "_reference": "bool",
                     "fallback": "bool", "num_calls": "long", "num_abstentions": "long",
                     "num_fallbacks": "long"},
    keys.INCORPORATION: {"applied": "bool", "ref_distance": "float", "nominal_distance": "float",
                         "max_abs": "float", "diverged": "bool", "num_interventions": "long",
                         "num_diverged": "long", "num_nonfinite": "long", "held": "bool", "num_held": "long"},
}
WRAPPER_CLASSES = [getattr(wrappers, n) for n in wrappers.__all__ if inspect.isclass(getattr(wrappers, n))]




def _family(t: torch.Tensor) -> str:
    if t.dtype == torch.bool:
        return "bool"
    if t.dtype == torch.long:
        return "long"
    return "float" if t.is_floating_point() else str(t.dtype)


def check_info(info: dict, num_envs: int, seen: dict[str, set[str]]) -> None:
    """Asserts the §5 rules on one info dict and records the leaves it holds in ``seen``."""
    assert "eve" in info and isinstance(info["eve"], dict)
    for sub, leaves in info["eve"].items():
        assert sub in CONTRACT, f"info['eve'][{sub!r}] is not declared in eve_gym.keys.CONTRACT"
        undeclared = set(leaves) - CONTRACT[sub][1]
        assert not undeclared, f"info['eve'][{sub!r}] writes undeclared leaves {sorted(undeclared)}"
        seen.setdefault(sub, set()).update(leaves)
        if sub == TIMING:
            assert all(type(v) is float and v >= 0 for v in leaves.values()), leaves
            continue
        for name, value in leaves.items():
            where = f"info['eve'][{sub!r}][{name!r}]"
            if FAMILY[sub][name] == "list":
                assert isinstance(value, list) and len(value) == num_envs, where
                continue
            assert torch.is_tensor(value), f"{where} is a {type(value).__name__}, not a tensor"
            assert value.ndim >= 1 and value.shape[0] == num_envs, f"{where} has shape {tuple(value.shape)}"
            assert _family(value) == FAMILY[sub][name], f"{where} is {value.dtype}, not {FAMILY[sub][name]}"
            if name.startswith("_"):
                assert value.shape == (num_envs,), where
            if name.startswith("num_"):
                assert (value >= 0).all(), where


def writes_section(cls: type) -> str:
    doc = inspect.getdoc(cls) or ""
    match = re.search(r"^Writes:\n(.*?)^Spaces:", doc, flags=re.S | re.M)
    assert match, f"{cls.__name__} has no `Writes:` section followed by `Spaces:`"
    return match.group(1)


def mentions(text: str, leaf: str) -> bool:
    return re.search(rf"(?<![\w]){re.escape(leaf)}(?![\w])", text) is not None


# ---------------------------------------------------------------------- the fake stack
class FakeSignals:
    """Constant MS-HAB pick signals: the robot never touches anything."""

    def reset(self, env_idx) -> None:
        pass

    def step(self, env, info) -> dict[str, torch.Tensor]:
        z = torch.zeros(env.num_envs)
        return {"robot_target_pairwise_force": z, "is_grasped": z.bool(), "robot_cumulative_force": z}


class FirstCandidate:
    name, uses_candidates = "first", True

    async def averify(self, inp):
        return VerifierOutput(self.name, inp.candidates[0], choice=0)


def ctx(env, b, info):
    c = info["eve"]["candidates"]["chunks"][b].numpy()
    return VerifierInput("", {}, {}, np.zeros(7), "fake", -np.ones(A), np.ones(A), candidates=c)


def fake_layers(num_envs: int = B, max_episode_steps: int = 5) -> list[gym.Env]:
    """The canonical stack on the fakes, innermost first: each entry wraps the previous one."""
    policy = ScriptedPolicy(chunk_size=H, n_action_steps=N_ACT)
    layers = [EpisodeOutcome(FakeChunkEnv(num_envs=num_envs, max_episode_steps=max_episode_steps),
                             subtask="pick", signals=FakeSignals())]
    layers.append(ChunkExecution(layers[-1], chunk_size=H, n_action_steps=N_ACT))
    layers.append(CandidateSampling(layers[-1], policy, num_candidates=K))
    layers.append(STACMonitor(layers[-1], threshold=0.0, n_action_steps=N_ACT, triggers=("always",)))
    layers.append(VerifierEnsemble(layers[-1], [FirstCandidate()], context_fn=ctx))
    layers.append(GuidedIncorporation(layers[-1], policy, method="override"))
    return layers


def run(env: gym.Env, num_envs: int, replans: int, seen: dict[str, set[str]]) -> None:
    """Reset, then step the nominal chunk, partially resetting finished envs; checks every info."""
    _, info = env.reset(seed=0)
    check_info(info, num_envs, seen)
    for _ in range(replans):
        chunk = nominal_chunk(info) if "candidates" in info["eve"] else torch.zeros(num_envs, H, A)
        if isinstance(env.unwrapped, FakeChunkEnv) and not env.has_wrapper_attr("chunk_size"):
            chunk = chunk[:, 0]  # EpisodeOutcome alone steps one action
        _, _, term, trunc, info = env.step(chunk)
        check_info(info, num_envs, seen)
        done = (torch.as_tensor(term) | torch.as_tensor(trunc)).reshape(-1)
        if done.any():
            _, info = env.reset(options={"env_idx": done.nonzero().reshape(-1)})
            check_info(info, num_envs, seen)
    # and one partial reset of a running env
    _, info = env.reset(options={"env_idx": [num_envs - 1]})
    check_info(info, num_envs, seen)


def test_contract_fake_stack_writes_only_declared_typed_leaves():
    seen: dict[str, set[str]] = {}
    run(fake_layers()[-1], B, replans=5, seen=seen)
    assert set(seen) == set(CONTRACT)  # every sub-key is written
    for sub, (_, declared) in CONTRACT.items():
        assert seen[sub] == declared, f"{sub}: declared but never written: {sorted(declared - seen[sub])}"


def test_contract_each_writer_documents_every_leaf_it_writes():
    layers = fake_layers()
    before_sub: set[str] = set()
    before_timing: set[str] = set()
    for layer in layers:
        seen: dict[str, set[str]] = {}
        run(layer, B, replans=3, seen=seen)
        new_subs = set(seen) - before_sub - {TIMING}
        new_timing = seen.get(TIMING, set()) - before_timing
        name, text = type(layer).__name__, writes_section(type(layer))
        assert new_subs, f"{name} writes no sub-key of its own"
        for sub in new_subs:
            writer = CONTRACT[sub][0]
            assert writer == name, f"info['eve'][{sub!r}] is written by {name}, not {writer}"
            assert mentions(text, f'info["eve"]["{sub}"]'), f"{name}'s Writes: does not name {sub!r}"
            for leaf in seen[sub]:
                assert mentions(text, leaf), f"{name}'s Writes: section does not mention {leaf!r}"
        for leaf in new_timing:
            assert mentions(text, leaf), f"{name}'s Writes: section does not mention timing {leaf!r}"
        before_sub |= set(seen)
        before_timing |= new_timing
    assert before_timing == CONTRACT[TIMING][1]


def test_contract_keys_docstring_table_lists_every_declared_leaf():
    doc = keys.__doc__
    for sub, (writer, leaves) in CONTRACT.items():
        row = next((line for line in doc.splitlines() if line.startswith(f"| ``{sub}``")), None)
        assert row is not None, f"keys.py's table has no row for {sub!r}"
        assert writer in row
        for leaf in leaves:
            assert mentions(row, leaf), f"keys.py's table row {sub!r} does not mention {leaf!r}"


def test_contract_claim_refuses_a_second_writer():
    info: dict = {}
    claim(info, keys.STAC, {"score": torch.zeros(1)}, writer="A")
    match = r"B: info\['eve'\]\['stac'\] was already written.*in the stack twice"
    with pytest.raises(RuntimeError, match=match):
        claim(info, keys.STAC, {}, writer="B")


def test_contract_a_wrapper_stacked_twice_fails_loudly():
    inner = fake_layers()[3]  # ... -> STACMonitor
    twice = STACMonitor(inner, threshold=0.0, n_action_steps=N_ACT)
    with pytest.raises(RuntimeError, match="STACMonitor: info\\['eve'\\]\\['stac'\\] was already written"):
        twice.reset(seed=0)


@pytest.mark.parametrize("cls", WRAPPER_CLASSES, ids=lambda c: c.__name__)
def test_contract_public_wrapper_docstrings_have_the_sections(cls):
    doc = inspect.getdoc(cls)
    for section in ("Reads:", "Writes:", "Spaces:", "Example:", "Change logs:"):
        assert re.search(rf"^{section}", doc, flags=re.M), f"{cls.__name__} docstring lacks {section!r}"
    assert ">>>" in doc.split("Example:")[1], f"{cls.__name__}'s Example: has no doctest"
    assert doc.index("Writes:") < doc.index("Spaces:") < doc.index("Example:") < doc.index("Change logs:")


@pytest.mark.parametrize("cls", WRAPPER_CLASSES, ids=lambda c: c.__name__)
def test_contract_wrapper_options_are_keyword_only(cls):
    params = list(inspect.signature(cls.__init__).parameters.values())[1:]  # drop self
    positional = [p.name for p in params if p.kind is not inspect.Parameter.KEYWORD_ONLY]
    assert positional[0] == "env" and set(positional[1:]) <= {"policy", "verifiers"}, positional


def test_contract_wrappers_all_imports():
    for name in wrappers.__all__:
        obj = getattr(wrappers, name)
        assert obj is not None
        if inspect.isclass(obj):
            assert issubclass(obj, gym.Wrapper)
            module = importlib.import_module(obj.__module__)
            assert name in module.__all__ and getattr(module, name) is obj
    namespace: dict = {}
    exec("from eve_gym.wrappers import *", namespace)  # noqa: S102 - the star import itself is the check
    assert set(wrappers.__all__) <= set(namespace)
    assert {c.__name__ for c in WRAPPER_CLASSES} == {w for w, _ in CONTRACT.values()} - {"every wrapper"}
    for name in keys.__all__:
        assert hasattr(keys, name)


# ---------------------------------------------------------------------- a real ManiSkill3 stack
@pytest.mark.sim
def test_contract_maniskill_stack_writes_only_declared_typed_leaves():
    from eve_gym.envs import make_env
    from eve_gym.policies.configuration import PolicyConfig
    from eve_gym.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from eve_gym.stack import make_steered
    from eve_gym.tasks.adapters import TASKS
    from eve_gym.verifiers.oracle import OracleVerifier

    torch.manual_seed(0)
    cfg = PolicyConfig(obs_dim_raw=42, obs_keep=[i for i in range(42) if not 9 <= i <= 17], action_dim=4,
                       down_dims=[8, 16], num_inference_steps=3)
    policy = DiffusionPolicy(cfg).eval()
    task = TASKS["PickCube-v1"]
    env = make_env("PickCube-v1", control_mode="pd_ee_delta_pos", max_episode_steps=150)
    try:
        steered = make_steered(env, policy, task=task, num_candidates=4, triggers=("always",),
                               verifiers=[OracleVerifier("pivot", target_fn=task.oracle),
                                          OracleVerifier("primitive", target_fn=task.oracle)])
        seen: dict[str, set[str]] = {}
        _, info = steered.reset(seed=0)
        check_info(info, 1, seen)
        for _ in range(2):
            _, _, _, _, info = steered.step(nominal_chunk(info))
            check_info(info, 1, seen)
        assert set(seen) == set(CONTRACT)
        for sub, (_, declared) in CONTRACT.items():
            # labels / events appear only at an episode's end, which 2 replans do not reach
            assert declared - seen[sub] <= {"labels", "events"}, (sub, sorted(declared - seen[sub]))
    finally:
        env.close()
