"""Tracks each episode's success and MS-HAB events, and labels it when it ends."""
from __future__ import annotations

import copy

import gymnasium as gym
import torch

from eve_gym.keys import EPISODE, claim
from eve_gym.ops.failure_modes import EpisodeEventRecorder, label_code
from eve_gym.wrappers._util import as_bool, reset_index, row_info, runs_whole_chunk

__all__ = ["EpisodeOutcome"]


class EpisodeOutcome(gym.Wrapper):
    """Per-step episode bookkeeping with ManiSkill's success names and MS-HAB failure modes.

    Wrap the per-step env (inside :class:`ChunkExecution`). Each step it updates ``success_once``
    (success at any step) and ``success_at_end`` (success on the latest step), the return and the
    length; if ``signals`` is given (an object with ``reset(env_idx)`` and ``step(env, info) ->
    dict`` of per-step MS-HAB signals, e.g. :class:`eve_gym.tasks.signals.EventSignals`), it records
    them and, when an episode ends, labels it with :func:`eve_gym.ops.failure_modes.label_episode`.
    Cost: one dict of B scalars per step.

    Reads:
        ``info["success"]`` from the env.
    Writes:
        info["eve"]["episode"]: ``success_once``, ``success_at_end``, ``done`` (B,) bool; ``return``
        (B,) float; ``episode_len`` (B,) long; ``failure_mode`` (B,) long (-1 until labelled),
        ``_failure_mode`` (B,) bool; ``cumulative_force`` (B,) float (NaN without signals); and at
        episode end ``labels`` / ``events``: lists of B python values (None for envs still running).
    Spaces:
        unchanged.

    Example:
        >>> from eve_gym.testing import FakeChunkEnv
        >>> env = EpisodeOutcome(FakeChunkEnv(max_episode_steps=2))
        >>> _ = env.reset(seed=0)
        >>> _ = env.step(torch.zeros(1, 2)); *_, info = env.step(torch.zeros(1, 2))
        >>> info["eve"]["episode"]["done"].tolist(), info["eve"]["episode"]["episode_len"].tolist()
        ([True], [2])

    On an env that goes on with the other rows after one ended (``runs_whole_chunk``: a
    :class:`~eve_gym.vector.CPUVectorEnv`, a batched ManiSkill GPU env) a row's episode is frozen at
    its end until that row is reset: its counters stop, ``done`` stays True, its label stays.

    Change logs:
        v0.1.0: added.
        v0.4.0: a finished row is frozen until its reset (envs that step the other rows on).
    """

    def __init__(self, env: gym.Env, *, subtask: str | None = None, signals=None,
                 cumulative_force_limit: float | None = None) -> None:
        if signals is not None and subtask is None:
            raise ValueError("`subtask` is required when `signals` is given (e.g. 'pick', 'place', 'open')")
        super().__init__(env)
        self.num_envs = int(getattr(env.unwrapped, "num_envs", 1))
        self.subtask, self.signals, self.force_limit = subtask, signals, cumulative_force_limit
        b = self.num_envs
        self.success_once = torch.zeros(b, dtype=torch.bool)
        self.success_now = torch.zeros(b, dtype=torch.bool)
        self.ret = torch.zeros(b)
        self.length = torch.zeros(b, dtype=torch.long)
        self.cum_force = torch.full((b,), float("nan"))
        self.recorders = [EpisodeEventRecorder() for _ in range(b)]
        # an env that goes on with the other rows after one ended: that row's episode is frozen at its end
        self.hold_finished = runs_whole_chunk(env)
        self.finished = torch.zeros(b, dtype=torch.bool)
        self.labels: list = [None] * b
        self.events: list = [None] * b
        subs = getattr(env.unwrapped, "sub_envs", None)
        # a vector of one-env envs: one signals object per row, each reading its own env
        self.row_signals = None if (signals is None or subs is None) else [copy.deepcopy(signals) for _ in subs]

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        idx = reset_index(options, self.num_envs)
        self.success_once[idx] = False
        self.success_now[idx] = False
        self.ret[idx] = 0.0
        self.length[idx] = 0
        self.cum_force[idx] = float("nan")
        for i in idx.tolist():
            self.recorders[i].reset()
        self.finished[idx] = False
        for i in idx.tolist():
            self.labels[i] = self.events[i] = None
        if self.row_signals is not None:
            for i in idx.tolist():
                self.row_signals[i].reset(torch.zeros(1, dtype=torch.long))
        elif self.signals is not None:
            self.signals.reset(idx)
        claim(info, EPISODE, self._payload(torch.zeros(self.num_envs, dtype=torch.bool), None, None),
              writer="EpisodeOutcome")
        return obs, info

    def step(self, action):
        obs, reward, term, trunc, info = self.env.step(action)
        b = self.num_envs
        success = as_bool(info.get("success", False), b)
        live = ~self.finished if self.hold_finished else torch.ones(b, dtype=torch.bool)
        self.success_now = torch.where(live, success, self.success_now)
        self.success_once |= success & live
        r = torch.as_tensor(reward, dtype=torch.float32).reshape(-1).expand(b)
        self.ret += torch.where(live, r, torch.zeros_like(r))
        self.length += live.long()
        if self.signals is not None:
            sig = self._signals(info)
            if "robot_cumulative_force" in sig:
                force = torch.as_tensor(sig["robot_cumulative_force"], dtype=torch.float32).reshape(b)
                self.cum_force = torch.where(live, force, self.cum_force)
            for i in live.nonzero().reshape(-1).tolist():
                self.recorders[i].append(bool(success[i]), **{k: float(v.reshape(b)[i]) for k, v in sig.items()})
        done = as_bool(term, b) | as_bool(trunc, b)
        if self.hold_finished:
            new = done & live
            done = self.finished | new
        else:
            new = done
        labels, events = (None, None)
        if bool(done.any()):
            if self.signals is not None:
                for i in new.nonzero().reshape(-1).tolist():
                    self.labels[i], self.events[i] = self.recorders[i].label(
                        self.subtask, cumulative_force_limit=self.force_limit)
            labels = [self.labels[i] if bool(done[i]) else None for i in range(b)]
            events = [self.events[i] if bool(done[i]) else None for i in range(b)]
        if self.hold_finished:
            self.finished = done.clone()
        claim(info, EPISODE, self._payload(done, labels, events), writer="EpisodeOutcome")
        return obs, reward, term, trunc, info

    def _signals(self, info: dict) -> dict:
        """This step's MS-HAB signals, (B,) each: one call on a batched env, one per row on a vector."""
        if self.row_signals is None:
            return self.signals.step(self.env.unwrapped, info)
        rows = [s.step(e, row_info(info, i)) for i, (s, e) in enumerate(zip(self.row_signals,
                                                                          self.env.unwrapped.sub_envs))]
        return {k: torch.cat([torch.as_tensor(r[k]).reshape(-1) for r in rows]) for k in rows[0]}

    def _payload(self, done, labels, events) -> dict:
        codes = torch.full((self.num_envs,), -1, dtype=torch.long)
        if labels is not None:
            codes = torch.tensor([label_code(x) if x is not None else -1 for x in labels], dtype=torch.long)
        out = {"success_once": self.success_once.clone(), "success_at_end": self.success_now.clone(),
               "done": done, "return": self.ret.clone(), "episode_len": self.length.clone(),
               "failure_mode": codes, "_failure_mode": codes >= 0, "cumulative_force": self.cum_force.clone()}
        if labels is not None:
            out["labels"], out["events"] = labels, events
        return out
