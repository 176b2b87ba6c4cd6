"""STAC-style intervention trigger: MMD between consecutive candidate sets on their overlap."""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import gymnasium as gym
import torch

from eve_gym.keys import CANDIDATES, STAC, claim
from eve_gym.ops.mmd import stac_score
from eve_gym.ops.triggers import any_of, cumulative_trigger, fixed_rate_trigger, per_step_trigger, progress_stalled
from eve_gym.wrappers._util import reset_index, set_timing

__all__ = ["STACMonitor"]

TRIGGERS = ("stac", "progress", "fixed_rate", "always", "never")


class STACMonitor(gym.Wrapper):
    """Scores temporal action consistency at every replan and decides when to ask the verifiers.

    At replan t it compares the candidates of replan t-1 on rows [k, H) with those of replan t on
    rows [0, H-k) (k = ``n_action_steps``) by the biased RBF MMD of ``eve_gym.ops.mmd.stac_score``
    and keeps the plain running sum per episode. Trigger modes:

    * ``mode="cumulative"`` (STAC, Agia et al.): alarm when the cumulative score >= ``threshold``;
      once the sum passes the threshold, every later replan of the episode alarms.
    * ``mode="per_step"`` (the EVE paper's Algorithm 1 reading): alarm when this replan's score >=
      ``threshold``.

    ``triggers`` composes detectors with any-of: ``"stac"`` (the above), ``"progress"`` (no task
    progress over ``progress_window`` replans: ``progress_fn(env) -> (B,)`` higher = better; catches
    quiet stalls that MMD misses), ``"fixed_rate"`` (every ``every`` replans, the control),
    ``"always"`` (verify at every replan, RoboMonkey-style) and ``"never"`` (score only). Scores are
    computed whatever the triggers, so the unsteered arm still records them for AUROC. Thresholds
    calibrated at one K do not transfer to another K (the estimator's floor is ~2/K).

    A reset scores nothing (no env step separates its candidates from the previous ones). A partial
    reset (``options["env_idx"]``) changes only the reset rows: the other envs keep their sums,
    counters and progress window, and are not triggered again by it (their last trigger stands).

    Reads:
        info["eve"]["candidates"]["chunks"] (B, K, H, A).
    Writes:
        info["eve"]["stac"]: ``score`` (B,) float (NaN on the first replan), ``_score`` (B,) bool,
        ``cumulative`` (B,) float, ``max_score`` (B,) float, ``triggered`` (B,) bool,
        ``num_triggers`` (B,) long. info["eve"]["timing"]["stac_s"].
    Spaces:
        unchanged.

    Example:
        >>> from eve_gym.testing import FakeChunkEnv, ScriptedPolicy
        >>> from eve_gym.wrappers import CandidateSampling, ChunkExecution
        >>> p = ScriptedPolicy(chunk_size=4, n_action_steps=2)
        >>> env = ChunkExecution(FakeChunkEnv(), chunk_size=4, n_action_steps=2)
        >>> env = STACMonitor(CandidateSampling(env, p, num_candidates=8), threshold=0.5, n_action_steps=2)
        >>> _, info = env.reset(seed=0)
        >>> _, *_, info = env.step(torch.zeros(1, 4, 2))
        >>> bool(info["eve"]["stac"]["_score"][0]), info["eve"]["stac"]["triggered"].dtype
        (True, torch.bool)

    Change logs:
        v0.1.0: added.
        v0.1.0: a partial reset no longer scores, triggers or shifts the progress window of the other envs.
    """

    def __init__(self, env: gym.Env, *, threshold: float, n_action_steps: int,
                 mode: str = "cumulative", gamma: float | str | None = None,
                 action_dims: Sequence[int] | None = None, triggers: Sequence[str] = ("stac",),
                 every: int = 4, progress_fn: Callable | None = None, progress_window: int = 3,
                 progress_min_delta: float = 0.005) -> None:
        if threshold < 0:
            raise ValueError(f"`threshold` must be >= 0, got {threshold}")
        if mode not in ("cumulative", "per_step"):
            raise ValueError(f"`mode` must be 'cumulative' or 'per_step', got {mode!r}")
        bad = [t for t in triggers if t not in TRIGGERS]
        if bad or not triggers:
            raise ValueError(f"`triggers` must be a non-empty subset of {TRIGGERS}, got {tuple(triggers)}")
        if "progress" in triggers and progress_fn is None:
            raise ValueError("the 'progress' trigger needs `progress_fn(env) -> (B,) progress`")
        if every < 1:
            raise ValueError(f"`every` must be >= 1, got {every}")
        if not env.has_wrapper_attr("num_candidates"):
            raise TypeError("STACMonitor must wrap a stack that contains CandidateSampling")
        super().__init__(env)
        self.threshold, self.n_action_steps, self.mode = float(threshold), n_action_steps, mode
        self.gamma, self.action_dims, self.triggers = gamma, action_dims, tuple(triggers)
        self.every, self.progress_fn = every, progress_fn
        self.progress_window, self.progress_min_delta = progress_window, progress_min_delta
        b = self.num_envs = int(getattr(env.unwrapped, "num_envs", 1))
        self.prev: torch.Tensor | None = None
        self.cumulative = torch.zeros(b)
        self.max_score = torch.full((b,), float("nan"))
        self.num_triggers = torch.zeros(b, dtype=torch.long)
        self.replan = torch.zeros(b, dtype=torch.long)
        self.has_prev = torch.zeros(b, dtype=torch.bool)
        self.progress: list[torch.Tensor] = []

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        idx = reset_index(options, self.num_envs)
        self.cumulative[idx] = 0.0
        self.max_score[idx] = float("nan")
        self.num_triggers[idx] = 0
        self.replan[idx] = 0
        self.has_prev[idx] = False
        if len(idx) == self.num_envs:
            self.progress = []
        elif self.progress:
            hist = torch.stack(self.progress, 1)
            hist[idx] = float("nan")
            self.progress = list(hist.unbind(1))
        self._update(info, first=True, reset_idx=idx)
        return obs, info

    def step(self, action):
        obs, reward, term, trunc, info = self.env.step(action)
        self.replan += 1
        self._update(info)
        return obs, reward, term, trunc, info

    def _update(self, info: dict, first: bool = False, reset_idx=None) -> None:
        t0 = time.perf_counter()
        curr = info["eve"][CANDIDATES]["chunks"]
        b = self.num_envs
        score = torch.full((b,), float("nan"))
        # NOTE: at a (partial) reset no env step separates `curr` from `prev`, so nothing is scored,
        # and only the reset rows may trigger (the others were already decided at the last step).
        active = torch.ones(b, dtype=torch.bool)
        if first and reset_idx is not None:
            active = torch.zeros(b, dtype=torch.bool)
            active[reset_idx] = True
        valid = self.has_prev & ~torch.as_tensor(first)
        if self.prev is not None and bool(valid.any()):
            s = stac_score(self.prev.float(), curr.float(), self.n_action_steps, gamma=self.gamma,
                           action_dims=self.action_dims)
            score = torch.where(valid, torch.as_tensor(s, dtype=torch.float32).reshape(b), score)
        self.cumulative = torch.where(valid, self.cumulative + score.nan_to_num(0.0), self.cumulative)
        self.max_score = torch.where(valid, torch.fmax(self.max_score, score), self.max_score)
        self.prev = curr.detach().clone()
        self.has_prev[:] = True
        masks = []
        if "stac" in self.triggers:
            m = (cumulative_trigger(self.cumulative, self.threshold) if self.mode == "cumulative"
                 else per_step_trigger(score, self.threshold))
            masks.append(m & valid)
        if "progress" in self.triggers:
            p = torch.as_tensor(self.progress_fn(self.env.unwrapped), dtype=torch.float32).reshape(b)
            if first and self.progress and not bool(active.all()):
                # partial reset: restart the reset rows' window in place; the others keep theirs
                self.progress[-1] = torch.where(active, p, self.progress[-1])
            else:
                self.progress.append(p)
            masks.append(progress_stalled(torch.stack(self.progress, 1), self.progress_window,
                                          self.progress_min_delta))
        if "fixed_rate" in self.triggers:
            masks.append(fixed_rate_trigger(self.replan, self.every) & (self.replan > 0))
        if "always" in self.triggers:
            masks.append(torch.ones(b, dtype=torch.bool))
        if "never" in self.triggers:
            masks.append(torch.zeros(b, dtype=torch.bool))
        triggered = any_of(*masks) & active
        self.num_triggers += triggered.long()
        claim(info, STAC, {"score": score, "_score": valid, "cumulative": self.cumulative.clone(),
                           "max_score": self.max_score.clone(), "triggered": triggered,
                           "num_triggers": self.num_triggers.clone()}, writer="STACMonitor")
        set_timing(info, "stac_s", time.perf_counter() - t0)
