"""Helpers the tests share (one home): the recording wrapper, the fake wrapper stack, tiny policies, ports.

Imported as ``from tests.helpers import ...`` (setup.cfg's ``[tool:pytest] pythonpath = .``); fixtures live in
tests/conftest.py. Loopback ports: :func:`eve_gym.testing.policy_servers.free_port`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch

from eve_gym.policies.configuration import PolicyConfig
from eve_gym.testing import FakeChunkEnv
from eve_gym.wrappers import CandidateSampling, ChunkExecution, STACMonitor, VerifierEnsemble

__all__ = ["RecordSteps", "fake_stack", "generator", "policy_inputs", "tiny_policy"]


class RecordSteps(gym.Wrapper):
    """Keeps what every per-step call received and returned: ``actions`` (what the env executed: FakeChunkEnv's
    ``info["action"]``, its clamped echo, else the action it was given), ``rewards`` and ``obs``."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.actions: list[torch.Tensor] = []
        self.rewards: list[torch.Tensor] = []
        self.obs: list[torch.Tensor] = []

    def step(self, action):
        obs, reward, term, trunc, info = self.env.step(action)
        executed = info["action"] if isinstance(info, dict) and "action" in info else torch.as_tensor(action)
        self.actions.append(executed.clone())
        self.rewards.append(torch.as_tensor(reward).clone())
        self.obs.append(torch.as_tensor(obs).clone())
        return obs, reward, term, trunc, info

    def executed(self, last: int) -> torch.Tensor:
        """The last ``last`` executed actions, ``(B, last, A)``."""
        return torch.stack(self.actions[-last:], dim=1)


def fake_stack(
    policy,
    *,
    chunk_size: int,
    n_action_steps: int,
    num_candidates: int,
    num_envs: int = 1,
    env: gym.Env | None = None,
    n_obs_steps: int = 1,
    seed: int = 0,
    batched_rows: bool = False,
    monitor: dict | None = None,
    verifiers: Sequence | None = None,
    context_fn: Callable | None = None,
    **ensemble_kw,
) -> gym.Env:
    """The wrapper stack the wrapper tests build by hand, innermost first: ``env`` (a
    :class:`~eve_gym.testing.FakeChunkEnv` of ``num_envs`` rows by default) -> ChunkExecution (action offset
    ``n_obs_steps - 1``) -> CandidateSampling -> STACMonitor (``monitor``: its keyword arguments; None: no
    monitor) -> VerifierEnsemble (``verifiers`` with ``context_fn`` and ``ensemble_kw``; None: no ensemble)."""
    env = FakeChunkEnv(num_envs=num_envs) if env is None else env
    env = ChunkExecution(
        env,
        chunk_size=chunk_size,
        n_action_steps=n_action_steps,
        action_offset=n_obs_steps - 1,
        n_obs_steps=n_obs_steps,
    )
    env = CandidateSampling(env, policy, num_candidates=num_candidates, seed=seed, batched_rows=batched_rows)
    if monitor is not None:
        env = STACMonitor(env, n_action_steps=n_action_steps, **monitor)
    if verifiers is not None:
        env = VerifierEnsemble(env, verifiers, context_fn=context_fn, **ensemble_kw)
    return env


def tiny_policy(
    policy_type: str = "diffusion",
    *,
    seed: int = 0,
    obs_dim: int = 5,
    action_dim: int = 2,
    normalizers: tuple = (),
    **overrides,
):
    """A tiny untrained diffusion or flow-matching policy (down_dims 8, 16; actions in [-1, 1] unless
    ``overrides`` say otherwise) whose random weights are fixed by ``seed``; ``normalizers``: (obs, action)."""
    from eve_gym.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from eve_gym.policies.flow_matching.modeling_flow_matching import FlowMatchingPolicy

    kw = {"action_low": [-1.0] * action_dim, "action_high": [1.0] * action_dim, "down_dims": [8, 16], **overrides}
    cfg = PolicyConfig(policy_type=policy_type, obs_dim_raw=obs_dim, action_dim=action_dim, **kw)
    torch.manual_seed(seed)
    cls = DiffusionPolicy if policy_type == "diffusion" else FlowMatchingPolicy
    return cls(cfg, *normalizers).eval()


def policy_inputs(b: int, n_obs: int, obs_dim: int, horizon: int, action_dim: int):
    """Observations, a reference in [-0.25, 0.25] and initial noise, each from its own seed (1, 2, 3)."""
    obs = torch.randn(b, n_obs, obs_dim, generator=torch.Generator().manual_seed(1))
    z = 0.5 * torch.rand(b, horizon, action_dim, generator=torch.Generator().manual_seed(2)) - 0.25
    noise = torch.randn(b, horizon, action_dim, generator=torch.Generator().manual_seed(3))
    return obs, z, noise


def generator(seed: int = 5) -> torch.Generator:
    """A CPU torch generator seeded with ``seed``."""
    return torch.Generator().manual_seed(seed)


def translation_mapper(disp, grip, h: int):
    """A primitive mapper for oracle tests: the displacement spread evenly over ``h`` rows, translation rows masked."""
    traj = np.zeros((h, 4), np.float32)
    traj[:, :3] = np.asarray(disp) / h
    mask = np.zeros((h, 4), bool)
    mask[:, :3] = True
    return traj, mask
