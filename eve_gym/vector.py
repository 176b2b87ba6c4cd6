"""B single-env ManiSkill CPU envs presented as one batched torch env (``num_envs = B``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

__all__ = ["CPUVectorEnv", "ToCPU", "row_seeds", "to_device"]


def row_seeds(seed: Any, num_rows: int) -> list[int | None]:
    """One seed per reset row: a sequence of ``num_rows`` ints as given, an int ``s`` as ``s, s + 1, ...``.

    The int convention is eve_gym's per-episode one (episode ``i`` runs seed ``seed + i``), so a full
    reset of B rows with one int seeds them as B consecutive episodes. None gives None for every row.

    Example:
        >>> row_seeds(7, 3), row_seeds([4, 9], 2), row_seeds(None, 2)
        ([7, 8, 9], [4, 9], [None, None])
    """
    if seed is None:
        return [None] * num_rows
    arr = np.asarray(seed.cpu() if hasattr(seed, "cpu") else seed).reshape(-1)
    if not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"`seed` must be an int or a sequence of ints, got {seed!r}")
    if arr.size == 1:
        return [int(arr[0]) + i for i in range(num_rows)]
    if arr.size != num_rows:
        raise ValueError(f"`seed` has {arr.size} entries for {num_rows} reset rows")
    return [int(s) for s in arr]


def _cat(rows: Sequence[Any]) -> Any:
    """Joins the B rows' values of one info / obs entry along a leading batch dimension."""
    first = rows[0]
    if isinstance(first, dict):
        keys = [k for k in first if all(isinstance(r, dict) and k in r for r in rows)]
        return {k: _cat([r[k] for r in rows]) for k in keys}
    if torch.is_tensor(first):
        ts = [torch.as_tensor(r) for r in rows]
        if first.ndim == 0:
            return torch.stack(ts)
        if all(t.shape == first.shape for t in ts) and first.shape[0] == 1:
            return torch.cat(ts)
        return torch.stack(ts)
    if isinstance(first, (bool, int, float, np.generic, np.ndarray)):
        return torch.as_tensor(np.stack([np.asarray(r) for r in rows]))
    return list(rows)


class CPUVectorEnv(gym.Env):
    """B ManiSkill CPU envs (each built with ``num_envs=1``) stepped as one env with batch size B.

    ManiSkill's CPU backend refuses ``num_envs > 1`` in one env object; this class holds B of them
    and speaks the batched interface eve_gym's wrappers expect from a ManiSkill env: torch
    observations (B, D), rewards and flags (B,), info tensors with a leading B, and a partial reset
    of the rows ``options["env_idx"]`` with one seed per reset row (:func:`row_seeds`) while the
    other rows keep their state. The envs are stepped one after the other in this process (no
    threads: SAPIEN and torch are not called concurrently).

    A row whose episode ended (terminated or truncated) is held: later steps do not step it, and it
    reports its last observation, info and flags with reward 0 until it is reset. So a batch can
    execute a whole action chunk while some of its episodes end inside it, and each episode's
    trajectory is the one it has alone (``holds_finished = True``; :class:`~eve_gym.wrappers.ChunkExecution`
    then runs the chunk to its end for the rows still going).

    Per-row access for task code written for one ManiSkill env (privileged state, images, the
    verifier input): :meth:`row` returns ``(env_b.unwrapped, 0)``; :attr:`sub_envs` lists them.

    Example:
        >>> class One(gym.Env):  # a stand-in for a ManiSkill CPU env: (1, D) torch in and out
        ...     action_space = gym.spaces.Box(-1.0, 1.0, (2,))
        ...     observation_space = gym.spaces.Box(-9.0, 9.0, (1, 2))
        ...     def reset(self, *, seed=None, options=None):
        ...         self.t = torch.zeros(1, 2) + (seed or 0)
        ...         return self.t, {"success": torch.zeros(1, dtype=torch.bool)}
        ...     def step(self, a):
        ...         self.t = self.t + a
        ...         return self.t, torch.ones(1), self.t[:, :1] > 1, torch.zeros(1, dtype=torch.bool), {}
        >>> env = CPUVectorEnv([One(), One()])
        >>> obs, info = env.reset(seed=[0, 5])
        >>> obs[:, 0].tolist(), info["success"].shape
        ([0.0, 5.0], torch.Size([2]))
        >>> _, r, term, _, _ = env.step(torch.ones(2, 2))   # row 1 ends here (6 > 1)
        >>> _, r, term, _, _ = env.step(torch.ones(2, 2))   # row 1 is held: reward 0, still terminated
        >>> r.tolist(), term.tolist()
        ([1.0, 0.0], [True, True])

    Change logs:
        v0.4.0: added.
    """

    metadata = {"render_modes": []}
    holds_finished = True

    def __init__(self, envs: Sequence[gym.Env]) -> None:
        if not envs:
            raise ValueError("CPUVectorEnv needs at least one env")
        self.envs = list(envs)
        self.num_envs = len(self.envs)
        first = self.envs[0]
        single = getattr(first.unwrapped, "single_action_space", None) or first.action_space
        if not isinstance(single, gym.spaces.Box):
            raise TypeError(f"CPUVectorEnv needs a Box action space, got {single}")
        self.single_action_space = single
        shape = (self.num_envs, *single.shape)
        self.action_space = gym.spaces.Box(
            np.broadcast_to(single.low, shape), np.broadcast_to(single.high, shape), dtype=np.float32
        )
        self.single_observation_space = (
            getattr(first.unwrapped, "single_observation_space", None) or first.observation_space
        )
        self.spec = getattr(first.unwrapped, "spec", None)
        b = self.num_envs
        self._obs: list[Any] = [None] * b
        self._info: list[dict] = [{} for _ in range(b)]
        self._term = torch.zeros(b, dtype=torch.bool)
        self._trunc = torch.zeros(b, dtype=torch.bool)

    @classmethod
    def build(cls, make: Callable[[], gym.Env], num_envs: int) -> CPUVectorEnv:
        """``num_envs`` envs from ``make()`` (each a one-env ManiSkill CPU env); closes them on failure."""
        if num_envs < 1:
            raise ValueError(f"`num_envs` must be >= 1, got {num_envs}")
        envs: list[gym.Env] = []
        try:
            for _ in range(num_envs):
                envs.append(make())
        except BaseException:
            for e in envs:
                e.close()
            raise
        return cls(envs)

    @property
    def unwrapped(self):
        return self

    @property
    def sub_envs(self) -> list:
        """The B unwrapped ManiSkill envs, row order."""
        return [e.unwrapped for e in self.envs]

    def row(self, b: int) -> tuple[Any, int]:
        """``(unwrapped env of row b, 0)``: the env and index task code reads row ``b`` from."""
        return self.envs[int(b)].unwrapped, 0

    @property
    def done(self) -> torch.Tensor:
        """(B,) bool: the rows held at their episode's end (not stepped until reset)."""
        return self._term | self._trunc

    def reset(self, *, seed=None, options=None):
        options = dict(options or {})
        idx = options.pop("env_idx", None)
        if idx is None:
            rows = list(range(self.num_envs))
        else:
            t = torch.as_tensor(idx).reshape(-1)
            rows = (t.nonzero().reshape(-1) if t.dtype == torch.bool else t).long().tolist()
        for b, s in zip(rows, row_seeds(seed, len(rows))):
            obs, info = self.envs[b].reset(seed=s, options=options or None)
            self._obs[b], self._info[b] = obs, info
            self._term[b] = self._trunc[b] = False
        return self._batch_obs(), _cat(self._info)

    def step(self, action):
        a = torch.as_tensor(action)
        a = a.reshape(self.num_envs, *self.single_action_space.shape)
        reward = torch.zeros(self.num_envs)
        for b, env in enumerate(self.envs):
            if bool(self._term[b] | self._trunc[b]):
                continue  # held at its episode's end
            obs, r, term, trunc, info = env.step(a[b : b + 1])
            self._obs[b], self._info[b] = obs, info
            reward[b] = float(torch.as_tensor(r).reshape(-1)[0])
            self._term[b] = bool(torch.as_tensor(term).reshape(-1)[0])
            self._trunc[b] = bool(torch.as_tensor(trunc).reshape(-1)[0])
        return self._batch_obs(), reward, self._term.clone(), self._trunc.clone(), _cat(self._info)

    def _batch_obs(self):
        obs = self._obs
        if torch.is_tensor(obs[0]) or isinstance(obs[0], np.ndarray):
            return torch.cat([torch.as_tensor(o).reshape(1, *np.shape(o)[1:]) for o in obs])
        return _cat(obs)

    def get_sensor_images(self, *args, **kwargs):
        """Every row's sensor images, joined along the batch dimension (as a batched ManiSkill env)."""
        return _cat([e.unwrapped.get_sensor_images(*args, **kwargs) for e in self.envs])

    def close(self) -> None:
        for e in self.envs:
            e.close()


def to_device(x: Any, device: Any) -> Any:
    """``x`` (a tensor, or dicts / lists / tuples of them) with every tensor on ``device``."""
    if torch.is_tensor(x):
        return x.to(device)
    if isinstance(x, dict):
        return {k: to_device(v, device) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(to_device(v, device) for v in x)
    return x


class ToCPU(gym.Wrapper):
    """A batched env on another device (ManiSkill's GPU backend) seen from the CPU: actions go to the
    env's device, observations, rewards, flags and info come back as CPU tensors.

    eve_gym's wrappers keep their (B,) state on the CPU; the policy runs on its own ``--device``.
    Cost: one device-to-host copy of the (B, D) state per env step (the verifier input is built from
    rendered images on the CPU anyway).

    Change logs:
        v0.4.0: added.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.device = getattr(env.unwrapped, "device", torch.device("cpu"))
        self.num_envs = int(getattr(env.unwrapped, "num_envs", 1))

    def reset(self, *, seed=None, options=None):
        options = dict(options or {})
        if options.get("env_idx") is not None:
            options["env_idx"] = torch.as_tensor(options["env_idx"]).to(self.device)
        obs, info = self.env.reset(seed=seed, options=options or None)
        return to_device(obs, "cpu"), to_device(info, "cpu")

    def step(self, action):
        out = self.env.step(torch.as_tensor(action).to(self.device))
        return tuple(to_device(x, "cpu") for x in out)
