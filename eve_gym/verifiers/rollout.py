"""RolloutVerifier: scores candidate chunks by executing them in the simulator and restoring its state.

This is NOT a VLM and not a deployable verifier: it is a *privileged simulator* verifier. It saves the
env's state, executes each candidate's executed rows from that state, reads the env's own reward (sum)
or success, restores the state, and answers as a Pivot-style choice among the candidates (the same
:class:`~eve_gym.verifiers.base.VerifierOutput` as the Pivot and oracle verifiers, so aggregation and
every incorporator work unchanged). With all K candidates scored, ``incorporation="select"`` and a
trigger at every replan it is a best-of-K ceiling measured by the task's own reward, next to the
oracle's heuristic one. Its name, in records and logs, is ``"rollout"``.

State save / restore (:func:`state_functions`), detected on the base env below every wrapper:

* ManiSkill3: ``get_state_dict`` / ``set_state_dict`` (actors, articulations, controller targets);
* MuJoCo (Gymnasium's ``MujocoEnv``): ``data.qpos`` / ``qvel`` / ``act`` / ``time`` via ``set_state``;
* anything else: a user-given ``(save, restore)`` pair.

Besides the physics, every level of the wrapper chain (and the base env) has its plain attributes
snapshotted and restored: counters (``TimeLimit._elapsed_steps``, ManiSkill's ``_elapsed_steps``),
numpy / torch arrays in place, lists and deques of them (a delay queue), numpy and torch generators
(an action-noise wrapper's stream). So a call leaves the episode as it found it, classic-control envs
(whose whole state is ``env.state``) included.

Cost: ``num_paths`` x executed rows env steps plus one save and ``num_paths`` restores per call
(``benchmarks/bench_rollout.py``).
"""
from __future__ import annotations

import copy
import logging
from collections import deque
from collections.abc import Callable
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch

from eve_gym.ops.selection import select_diverse
from eve_gym.verifiers.base import VerifierInput, VerifierOutput, abstain, timed

__all__ = ["RolloutVerifier", "state_functions", "env_chain"]

logger = logging.getLogger(__name__)

SaveFn = Callable[[], Any]
RestoreFn = Callable[[Any], None]


def env_chain(env) -> list:
    """``env``, the envs it wraps, ..., the base env (through Gymnasium wrappers and BatchedEnv)."""
    out, cur = [], env
    while True:
        out.append(cur)
        inner = getattr(cur, "env", None)
        if inner is None or inner is cur or not isinstance(inner, (gym.Env, gym.vector.VectorEnv)):
            return out
        cur = inner


_SIMPLE = (bool, int, float, str, type(None), np.generic)


def _snap_value(v):
    """A restorable copy of ``v``, or ``_SKIP`` for what is not plain state (objects, modules, envs)."""
    if isinstance(v, _SIMPLE):
        return v
    if isinstance(v, torch.Tensor):
        return v.detach().clone()
    if isinstance(v, np.ndarray):
        return v.copy() if v.dtype != object else _SKIP
    if isinstance(v, torch.Generator):
        return ("torch.Generator", v.get_state())
    if isinstance(v, np.random.Generator):
        return ("np.Generator", copy.deepcopy(v.bit_generator.state))
    if isinstance(v, (list, tuple, deque)) and len(v) <= 4096 and all(
            isinstance(x, (*_SIMPLE, torch.Tensor, np.ndarray)) for x in v):
        return (type(v), [x.clone() if isinstance(x, torch.Tensor) else copy.copy(x) for x in v],
                getattr(v, "maxlen", None))
    return _SKIP


_SKIP = object()


_CHECKERS = ("PassiveEnvChecker", "OrderEnforcing", "EnvCompatibility")
"""Wrappers that hold only API-checking flags: never snapshotted (restoring them confuses the checks)."""


def _snapshot_attrs(obj) -> dict[str, Any]:
    snap: dict[str, Any] = {}
    if type(obj).__name__ in _CHECKERS:
        return snap
    for k, v in vars(obj).items():
        if k in ("env", "_env", "spec", "metadata"):
            continue
        s = _snap_value(v)
        if s is not _SKIP:
            snap[k] = s
    return snap


def _restore_attrs(obj, snap: dict[str, Any]) -> None:
    d = vars(obj)
    for k, s in snap.items():
        cur = d.get(k)
        if isinstance(s, torch.Tensor):
            if isinstance(cur, torch.Tensor) and cur.shape == s.shape and cur.dtype == s.dtype:
                cur.copy_(s)  # in place: others may hold the same tensor
            else:
                setattr(obj, k, s.clone())
        elif isinstance(s, np.ndarray):
            if isinstance(cur, np.ndarray) and cur.shape == s.shape and cur.flags.writeable:
                cur[...] = s
            else:
                setattr(obj, k, s.copy())
        elif isinstance(s, tuple) and len(s) == 2 and s[0] == "torch.Generator":
            cur.set_state(s[1])
        elif isinstance(s, tuple) and len(s) == 2 and s[0] == "np.Generator":
            cur.bit_generator.state = copy.deepcopy(s[1])
        elif isinstance(s, tuple) and len(s) == 3 and isinstance(s[0], type):
            kind, items, maxlen = s
            items = [x.clone() if isinstance(x, torch.Tensor) else copy.copy(x) for x in items]
            setattr(obj, k, deque(items, maxlen) if kind is deque else kind(items))
        else:
            setattr(obj, k, s)


def state_functions(env) -> tuple[SaveFn, RestoreFn, str]:
    """``(save, restore, kind)`` of the physics state of ``env``'s base env (see the module docstring).

    Raises:
        TypeError: the base env offers none of the known state interfaces (pass ``save``/``restore``).
    """
    base = env_chain(env)[-1]
    u = getattr(base, "unwrapped", base)
    if hasattr(u, "get_state_dict") and hasattr(u, "set_state_dict"):
        def save():
            return _clone(u.get_state_dict())

        def restore(s):
            _maniskill_restore(u, _clone(s))
        return save, restore, "maniskill"
    data = getattr(u, "data", None)
    if data is not None and hasattr(data, "qpos") and hasattr(data, "qvel") and hasattr(u, "set_state"):
        def save():
            return (data.qpos.copy(), data.qvel.copy(), data.act.copy() if data.act is not None else None,
                    float(data.time))

        def restore(s):
            qpos, qvel, act, t = s
            if act is not None and data.act is not None and data.act.size:
                data.act[:] = act
            u.set_state(qpos, qvel)  # copies and calls mj_forward
            data.time = t
        return save, restore, "mujoco"
    if hasattr(u, "state") or ".classic_control." in type(u).__module__:
        # classic control: the whole state is env.state (set at reset; restored with the attributes)
        return (lambda: None), (lambda s: None), "attributes"
    raise TypeError(f"{type(u).__name__} offers no state interface (get_state_dict/set_state_dict, MuJoCo "
                    "data.qpos/qvel, or .state): pass `save=` and `restore=` to RolloutVerifier")


def _maniskill_restore(u, state: dict) -> None:
    """``set_state_dict`` that leaves the env's state dict exactly as saved.

    On the CPU backend, re-posing an articulation's root moves it by float32 rounding (1.5e-8 m per
    set on the Panda's fixed base), so a root pose that already equals the saved one is not set again;
    its velocities and joints are. The controller state (``state["controller"]``), which
    ``set_state_dict`` does not restore, is restored too.
    """
    arts = state.get("articulations", {})
    keep: dict = {}
    if not getattr(u, "gpu_sim_enabled", False) and arts:
        now = u.get_state_dict().get("articulations", {})
        keep = {k: v for k, v in arts.items() if k in now and torch.equal(now[k][..., :7], v[..., :7])}
    u.set_state_dict({**state, "articulations": {k: v for k, v in arts.items() if k not in keep}})
    reg = u.scene.state_dict_registry.articulations
    for k, v in keep.items():
        row = np.asarray(v.reshape(-1, v.shape[-1])[0].cpu())
        art = reg[k]
        art.set_root_linear_velocity(row[7:10])
        art.set_root_angular_velocity(row[10:13])
        qpos, qvel = np.split(row[13:13 + art.max_dof * 2], 2)
        art.set_qpos(qpos)
        art.set_qvel(qvel)
    if "controller" in state and hasattr(u.agent, "set_controller_state"):
        u.agent.set_controller_state(state["controller"])


def _clone(x):
    if isinstance(x, dict):
        return {k: _clone(v) for k, v in x.items()}
    if isinstance(x, torch.Tensor):
        return x.detach().clone()
    if isinstance(x, np.ndarray):
        return x.copy()
    return copy.deepcopy(x)


def _flag(x, b: int) -> bool:
    t = torch.as_tensor(np.asarray(x.cpu() if isinstance(x, torch.Tensor) else x))
    return bool(t.reshape(-1)[b if t.numel() > 1 else 0])


def _num(x, b: int) -> float:
    t = torch.as_tensor(np.asarray(x.cpu() if isinstance(x, torch.Tensor) else x), dtype=torch.float64)
    return float(t.reshape(-1)[b if t.numel() > 1 else 0])


class RolloutVerifier:
    """Privileged simulator verifier: executes each candidate on a saved state, keeps the best (see module).

    Args:
        env: the per-step env to execute candidates on (batched torch, ManiSkill style: the env below
            :class:`~eve_gym.wrappers.ChunkExecution`, shift wrappers included, so the rollout sees the
            same dynamics as the episode).
        save, restore: the physics state functions; both or neither (None: :func:`state_functions`).
        score: "reward" (sum of the env's rewards over the executed rows) or "success" (any success
            over the rows, ties broken by the reward sum).
        num_paths: candidates scored per call (the most diverse, as the Pivot verifier draws them);
            None = all K.
        extra_rows: rows after the executed ones also rolled out (a longer look-ahead), 0 by default.
        continuation, lookahead: after a candidate's rows, ``lookahead`` more steps with the actions
            ``continuation(obs (B, D)) -> (B, A)`` (normally the policy's mean action), so that a
            candidate is scored by its return over ``rows + lookahead`` steps, not by the rewards of
            its own rows alone (which are myopic where the reward lags the action: Pendulum's
            reward of a step is computed from the state before it).

    Reads ``inp.candidates`` (K, H, A) and ``inp.meta`` ``env_idx``, ``action_offset``,
    ``n_action_steps``. Writes a ``VerifierOutput`` named ``"rollout"``: the chosen candidate as the
    trajectory, ``choice`` its index, ``reasoning`` the scores. A candidate whose rollout raises makes
    the call an abstention (the state is restored first).

    Example:
        >>> import gymnasium as gym
        >>> from eve_gym.batched import BatchedEnv
        >>> from eve_gym.verifiers.base import verify
        >>> env = BatchedEnv(gym.make("Pendulum-v1"))
        >>> _ = env.reset(seed=0)
        >>> before = env.env.unwrapped.state.copy()
        >>> cands = np.stack([np.full((4, 1), u, np.float32) for u in (-2.0, 0.0, 2.0)])
        >>> inp = VerifierInput("", {}, {}, np.zeros(7), "default", -2 * np.ones(1), 2 * np.ones(1),
        ...                     candidates=cands, meta={"env_idx": 0, "n_action_steps": 4})
        >>> out = verify(RolloutVerifier(env), inp)
        >>> out.verifier, out.choice in (0, 1, 2), bool((env.env.unwrapped.state == before).all())
        ('rollout', True, True)

    Change logs:
        v0.1.0: added.
    """

    name = "rollout"
    uses_candidates = True
    uses_images = False  # it reads the candidates and meta and rolls them out in the simulator

    def __init__(self, env, *, save: SaveFn | None = None, restore: RestoreFn | None = None,
                 score: Literal["reward", "success"] = "reward", num_paths: int | None = None,
                 extra_rows: int = 0, continuation: Callable | None = None, lookahead: int = 0) -> None:
        if (save is None) != (restore is None):
            raise ValueError("`save` and `restore` must be given together (or neither)")
        if score not in ("reward", "success"):
            raise ValueError(f"`score` must be 'reward' or 'success', got {score!r}")
        if num_paths is not None and num_paths < 1:
            raise ValueError(f"`num_paths` must be >= 1 or None, got {num_paths}")
        if extra_rows < 0:
            raise ValueError(f"`extra_rows` must be >= 0, got {extra_rows}")
        if lookahead < 0 or (lookahead > 0 and continuation is None):
            raise ValueError(f"`lookahead` must be >= 0 and needs a `continuation`, got {lookahead}")
        self.continuation, self.lookahead = continuation, lookahead
        self.env, self.score, self.num_paths, self.extra_rows = env, score, num_paths, extra_rows
        if save is None:
            save, restore, self.state_kind = state_functions(env)
        else:
            self.state_kind = "user"
        self._save, self._restore = save, restore
        self._chain = env_chain(env)
        self.num_envs = int(getattr(getattr(self._chain[-1], "unwrapped", None), "num_envs", 1) or 1)
        self.num_calls = 0
        self.num_env_steps = 0

    # ---------------------------------------------------------------- state
    def save_state(self):
        """The env's full state: physics plus every wrapper level's plain attributes."""
        levels = [self._chain[-1].unwrapped] if hasattr(self._chain[-1], "unwrapped") else []
        objs = list(dict.fromkeys([*self._chain, *levels], None))
        return self._save(), [(o, _snapshot_attrs(o)) for o in objs]

    def restore_state(self, state) -> None:
        physics, attrs = state
        for obj, snap in attrs:
            _restore_attrs(obj, snap)
        self._restore(physics)

    # ---------------------------------------------------------------- scoring
    def rollout_scores(self, candidates: np.ndarray, *, env_idx: int = 0, action_offset: int = 0,
                       n_action_steps: int | None = None) -> np.ndarray:
        """(K, 2) float64 per candidate: [any success (0/1), reward sum] over its executed rows.

        The env's state is restored after every candidate and at the end, even if a rollout raises.
        """
        cands = np.asarray(candidates, np.float32)
        k, h, a = cands.shape
        n = h - action_offset if n_action_steps is None else int(n_action_steps)
        rows = range(action_offset, min(h, action_offset + n + self.extra_rows))
        out = np.zeros((k, 2), np.float64)
        state = self.save_state()
        try:
            for i in range(k):
                done, obs = False, None
                for r in rows:
                    act = torch.zeros(self.num_envs, a)
                    act[env_idx] = torch.as_tensor(cands[i, r])
                    obs, done = self._step(act, out[i], env_idx)
                    if done:
                        break
                for _ in range(self.lookahead if not done else 0):
                    act = torch.as_tensor(self.continuation(obs), dtype=torch.float32).reshape(self.num_envs, a)
                    obs, done = self._step(act, out[i], env_idx)
                    if done:
                        break
                self.restore_state(state)
        finally:
            self.restore_state(state)
        return out

    def _step(self, act: torch.Tensor, out: np.ndarray, env_idx: int):
        obs, rew, term, trunc, info = self.env.step(act)
        self.num_env_steps += 1
        out[1] += _num(rew, env_idx)
        if "success" in info:
            out[0] = max(out[0], float(_flag(info["success"], env_idx)))
        return obs, _flag(term, env_idx) or _flag(trunc, env_idx)

    async def averify(self, inp: VerifierInput) -> VerifierOutput:
        return await timed(self._verify(inp))

    async def _verify(self, inp: VerifierInput) -> VerifierOutput:
        if inp.candidates is None:
            return abstain(self.name, "error", error="rollout needs candidates")
        cands = np.asarray(inp.candidates, np.float32)
        k = len(cands)
        if self.num_paths is None or self.num_paths >= k:
            drawn = np.arange(k)
        else:
            drawn = np.asarray(select_diverse(cands, self.num_paths))
        meta = inp.meta or {}
        try:
            scores = self.rollout_scores(cands[drawn], env_idx=int(meta.get("env_idx", 0)),
                                         action_offset=int(meta.get("action_offset", 0)),
                                         n_action_steps=meta.get("n_action_steps"))
        except Exception as e:  # noqa: BLE001 - a failed rollout is an abstention, never a crash
            logger.exception("rollout scoring failed")
            return abstain(self.name, "error", error=f"rollout failed: {type(e).__name__}: {e}")
        self.num_calls += 1
        key = scores[:, 1] if self.score == "reward" else scores[:, 0] * 1e9 + scores[:, 1]
        best = int(np.argmax(key))
        choice = int(drawn[best])
        shown = ", ".join(f"{int(d)}={s[1]:.3f}{'*' if s[0] else ''}" for d, s in zip(drawn, scores))
        reason = f"rollout ({self.state_kind} state, score={self.score}): reward sums {shown} (* = success)"
        return VerifierOutput(self.name, cands[choice].copy(), choice=choice, choice_label=f"candidate {choice}",
                              reasoning=reason, raw_reply=f"rollout chose candidate {choice}")
