"""Tests for SB3ChunkPolicy on untrained PPO and SAC models of gymnasium's Pendulum-v1 (Box(-2, 2, (1,)))."""

from __future__ import annotations

import pytest
import torch
from stable_baselines3 import PPO, SAC, TD3

from eve_gym.policies.base import PolicyMetadata
from eve_gym.policies.sb3 import SB3ChunkPolicy
from eve_gym.testing import FakeChunkEnv
from eve_gym.wrappers.guided_incorporation import GuidedIncorporation

ENV_ID, D, A, LIMIT = "Pendulum-v1", 3, 1, 2.0




# NOTE: module-scoped because building the models dominates; the tests only read them.
@pytest.fixture(scope="module")
def models() -> dict:
    torch.set_num_threads(1)
    return {
        "ppo": PPO("MlpPolicy", ENV_ID, n_steps=64, batch_size=64, seed=0, device="cpu"),
        "sac": SAC("MlpPolicy", ENV_ID, buffer_size=100, learning_starts=0, seed=0, device="cpu"),
    }


def make(models, algo: str = "ppo", **kwargs) -> SB3ChunkPolicy:
    kwargs = {"chunk_size": 8, "n_action_steps": 4, "control_mode": "default", "env_id": ENV_ID, **kwargs}
    return SB3ChunkPolicy(models[algo], **kwargs)


def obs(b: int = 3, o: int = 2) -> torch.Tensor:
    return torch.randn(b, o, D, generator=torch.Generator().manual_seed(1))


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("algo", ["ppo", "sac"])
@pytest.mark.parametrize("mode", ["hold", "iid"])
def test_sample_shape_dtype_and_rows(models, algo, mode):
    out = make(models, algo, mode=mode).sample(obs(), 5, generator=gen())
    assert out.shape == (3, 5, 8, A) and out.dtype == torch.float32
    rows_equal = torch.equal(out, out[:, :, :1].expand_as(out))
    assert rows_equal == (mode == "hold")


@pytest.mark.parametrize("algo", ["ppo", "sac"])
@pytest.mark.parametrize("mode", ["hold", "iid"])
def test_sample_reproducible_with_generator_and_global_rng_untouched(models, algo, mode):
    policy = make(models, algo, mode=mode)
    state = torch.get_rng_state()
    first = policy.sample(obs(), 6, generator=gen(3))
    assert torch.equal(torch.get_rng_state(), state)
    torch.manual_seed(123)  # the global RNG does not matter
    assert torch.equal(first, policy.sample(obs(), 6, generator=gen(3)))
    assert not torch.equal(first, policy.sample(obs(), 6, generator=gen(4)))
    noise = torch.randn(3, 6, 8, A, generator=gen(3))
    assert torch.equal(first, policy.sample(obs(), 6, noise=noise))


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_samples_differ_across_candidates(models, algo):
    out = make(models, algo).sample(obs(), 8, generator=gen())
    assert (out[:, 1:] != out[:, :1]).any(dim=(2, 3)).all()  # every candidate differs from the first


def test_sac_samples_within_action_bounds(models):
    out = make(models, "sac", mode="iid").sample(
        obs(16), 32, noise=3 * torch.randn(16, 32, 8, A, generator=gen())
    )
    assert out.abs().max() <= LIMIT
    assert out.abs().max() > 1.0  # rescaled from tanh's [-1, 1] to [-2, 2], not left in it


def test_ppo_samples_clipped_to_action_bounds(models):
    out = make(models, "ppo", mode="iid").sample(
        obs(), 8, noise=10 * torch.randn(3, 8, 8, A, generator=gen())
    )
    assert out.abs().max() == LIMIT


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_zero_noise_is_sb3_deterministic_action(models, algo):
    """eps = 0 gives the distribution's mode, which is what SB3's predict(deterministic=True) returns."""
    policy, o = make(models, algo), obs()
    out = policy.sample(o, 2, noise=torch.zeros(3, 2, 8, A))
    expected, _ = models[algo].predict(o[:, -1].numpy(), deterministic=True)
    torch.testing.assert_close(
        out[:, 0, 0], torch.as_tensor(expected, dtype=torch.float32), rtol=1e-5, atol=1e-6
    )
    torch.testing.assert_close(out[:, 0], out[:, 1], rtol=1e-6, atol=1e-7)  # same mean in every candidate row


def test_ppo_noise_scales_with_policy_std(models):
    """a = mean + std * eps with SB3's own std (exp(log_std), 1 for an untrained PPO)."""
    policy, o, model = make(models), obs(), models["ppo"]
    mean = policy.sample(o, 1, noise=torch.zeros(3, 1, 8, A))
    shifted = policy.sample(o, 1, noise=0.5 * torch.ones(3, 1, 8, A))
    std = model.policy.log_std.exp().detach()
    torch.testing.assert_close(shifted, torch.clamp(mean + 0.5 * std, -LIMIT, LIMIT))


def test_one_batched_distribution_call(models, monkeypatch):
    policy, model = make(models), models["ppo"]
    calls = []
    original = model.policy.get_distribution

    def counting(o):
        calls.append(tuple(o.shape))
        return original(o)

    monkeypatch.setattr(model.policy, "get_distribution", counting)
    policy.sample(obs(3), 7, generator=gen())
    assert calls == [(3 * 7, D)]


def test_only_newest_observation_is_used(models):
    policy, o = make(models), obs()
    changed = o.clone()
    changed[:, 0] += 5.0
    assert torch.equal(policy.sample(o, 4, generator=gen()), policy.sample(changed, 4, generator=gen()))


def test_metadata(models):
    meta = make(models, "sac", chunk_size=16, n_action_steps=8, control_mode="pd_ee_delta_pos").metadata
    assert meta == PolicyMetadata(
        chunk_size=16,
        n_action_steps=8,
        n_obs_steps=1,
        action_offset=0,
        action_dim=A,
        obs_dim=D,
        control_mode="pd_ee_delta_pos",
        env_id=ENV_ID,
        action_low=(-LIMIT,),
        action_high=(LIMIT,),
        gripper_index=-1,
    )
    custom = make(models, action_low=[-1.0], action_high=[1.0], gripper_index=None).metadata
    assert custom.action_low == (-1.0,) and custom.gripper_index is None


def test_no_guided_sample_so_guided_incorporation_rejects_it(models):
    policy = make(models)
    assert not hasattr(policy, "guided_sample")
    with pytest.raises(TypeError, match=r"`method='guided'` needs a policy with a denoiser .*SB3ChunkPolicy"):
        GuidedIncorporation(FakeChunkEnv(), policy, method="guided")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "mean"}, "`mode` must be one of"),
        ({"n_action_steps": 9}, r"`n_action_steps` must be in \[1, chunk_size=8\], got 9"),
        ({"chunk_size": 0}, "`chunk_size` must be >= 1, got 0"),
        ({"action_low": [-1.0, -1.0]}, "must have 1 entries"),
    ],
)
def test_constructor_rejects_bad_arguments(models, kwargs, match):
    with pytest.raises(ValueError, match=match):
        make(models, **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_samples": 0}, "`num_samples` must be >= 1, got 0"),
        ({"noise": torch.zeros(3, 2, 8, A)}, r"`noise` must have shape \(3, 4, 8, 1\)"),
        ({"obs_history": torch.zeros(3, D)}, r"`obs_history` must be \(B, O, D\)"),
    ],
)
def test_sample_rejects_bad_arguments(models, kwargs, match):
    args = {"obs_history": obs(), "num_samples": 4, **kwargs}
    with pytest.raises(ValueError, match=match):
        make(models).sample(**args)


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: TD3("MlpPolicy", ENV_ID, buffer_size=100, device="cpu"), "deterministic actor"),
        (lambda: PPO("MlpPolicy", ENV_ID, use_sde=True, n_steps=64, batch_size=64, device="cpu"), "gSDE"),
        (
            lambda: PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, device="cpu"),
            "Box observation and action",
        ),
        (lambda: object(), "must be a stable_baselines3 BaseAlgorithm"),
    ],
)
def test_unsupported_models_rejected(build, match):
    with pytest.raises(TypeError, match=match):
        SB3ChunkPolicy(build(), control_mode="default", env_id=ENV_ID)
