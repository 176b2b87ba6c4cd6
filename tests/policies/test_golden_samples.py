"""Golden samples of the shipped checkpoints: fixed observations and noise in, candidates and a guided chunk out.

As LeRobot pins its policies' outputs in test artifacts (tests/artifacts/policies/), each shipped checkpoint has
``tests/artifacts/golden/<name>.safetensors`` with the inputs and what sampling gave for them, written under the
pinned CPU numerics (eve_gym/numerics.py); the tests below sample again and compare.

Regenerate (only when a checkpoint or its sampler changes on purpose; say why in the commit):

    .venv/bin/python tests/policies/test_golden_samples.py --write [NAME ...]

Fields of a file (all float32 tensors):

* ``obs``: (1, O, D_raw) the observation history, uniform in [0, 1) from ``torch.Generator`` seed 0;
* ``candidates``: (1, K, H, A) ``policy.sample(obs, K, generator=seed 1)``, K = :data:`NUM_CANDIDATES`;
* ``reference``: (1, H, A) candidate 0 shifted by +0.05 on every action dim (a reachable target);
* ``guided``: (1, H, A) ``policy.guided_sample(obs, reference, guidance_scale=GUIDANCE_SCALE, generator=seed 2)``
  (absent for policies without guided sampling, e.g. the SB3 agent).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

import eve_gym
from eve_gym.policies.factory import available_checkpoints

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts" / "golden"
NUM_CANDIDATES = 4
GUIDANCE_SCALE = 2.0


def raw_obs_dim(policy) -> int:
    """D_raw, the flat observation size the policy reads (before its own transform)."""
    config = getattr(policy, "config", None)
    return int(getattr(config, "obs_dim_raw", None) or policy.metadata.obs_dim)


def golden_samples(policy) -> dict[str, torch.Tensor]:
    """The golden fields (module docstring) of ``policy``, computed now."""
    torch.set_num_threads(1)  # NOTE: a GEMM's reduction order depends on the thread count
    obs = torch.rand(1, policy.metadata.n_obs_steps, raw_obs_dim(policy), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        candidates = policy.sample(obs, NUM_CANDIDATES, generator=torch.Generator().manual_seed(1))
        out = {"obs": obs, "candidates": candidates.float().contiguous()}
        if hasattr(policy, "guided_sample"):
            reference = (candidates[:, 0] + 0.05).contiguous()
            guided = policy.guided_sample(
                obs, reference, guidance_scale=GUIDANCE_SCALE, generator=torch.Generator().manual_seed(2)
            )
            out |= {"reference": reference, "guided": guided.actions.float().contiguous()}
    return out


def load_golden(name: str) -> dict[str, torch.Tensor]:
    return load_file(ARTIFACTS / f"{name}.safetensors")


@pytest.mark.parametrize("name", available_checkpoints())
def test_sampling_reproduces_the_golden_samples(name):
    """Candidates and the guided chunk of each shipped checkpoint, for the committed inputs and seeds, equal the
    committed ones to 1e-5 (action units; exact on the machine that wrote them, the tolerance covers a last-bit
    difference between CPUs under the pinned numerics)."""
    want = load_golden(name)
    policy = eve_gym.load_policy(name)
    assert want["obs"].shape == (1, policy.metadata.n_obs_steps, raw_obs_dim(policy))
    got = golden_samples(policy)
    assert torch.equal(got["obs"], want["obs"])  # the same inputs: torch's generator is the same on every CPU
    assert set(got) == set(want)
    for key in sorted(set(want) - {"obs"}):
        torch.testing.assert_close(got[key], want[key], atol=1e-5, rtol=0, msg=f"{name}: {key}")


def test_every_shipped_checkpoint_has_golden_samples():
    assert sorted(p.stem for p in ARTIFACTS.glob("*.safetensors")) == sorted(available_checkpoints())


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Write the golden samples of the shipped checkpoints.")
    p.add_argument("--write", action="store_true", required=True)
    p.add_argument("names", nargs="*", help="checkpoints (default: every shipped one)")
    args = p.parse_args(argv)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    for name in args.names or available_checkpoints():
        fields = golden_samples(eve_gym.load_policy(name))
        save_file(fields, ARTIFACTS / f"{name}.safetensors")
        print(f"wrote {ARTIFACTS / name}.safetensors: " + ", ".join(f"{k} {tuple(v.shape)}" for k, v in fields.items()))


if __name__ == "__main__":
    main()
