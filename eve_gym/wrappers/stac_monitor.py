"""STAC-style intervention trigger: MMD between consecutive candidate sets on their overlap."""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import gymnasium as gym
import torch

from eve_gym.keys import CANDIDATES, CHUNK, STAC, claim
from eve_gym.ops.fiper import action_chunk_entropy, fiper_alarm, rnd_score
from eve_gym.ops.mmd import stac_score
from eve_gym.ops.triggers import (
    any_of,
    budget_trigger,
    chunk_dispersion,
    cumulative_trigger,
    first_n_trigger,
    fixed_rate_trigger,
    per_step_trigger,
    progress_stalled,
    random_trigger,
    refractory,
)
from eve_gym.seeding import derive_seed
from eve_gym.wrappers._util import per_row, reset_index, seed_rows, set_timing

__all__ = ["STACMonitor"]

TRIGGERS = ("stac", "progress", "fixed_rate", "always", "never", "random", "first_n", "budget", "dispersion",
            "event", "fiper")
BUDGET_SCORES = ("stac", "dispersion")
#: the random trigger's stream name (eve_gym.seeding): not the candidate sampler's stream
RANDOM_STREAM = "random-trigger"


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
    quiet stalls that MMD misses), ``"fixed_rate"`` (every ``every`` replans from replan ``every``,
    the control), ``"always"`` (verify at every replan, RoboMonkey-style), ``"never"`` (score only),
    ``"random"`` (Bernoulli(``random_p``) per replan, the matched-budget control; its generator is
    reseeded by ``reset(seed=...)`` from the episode seed, so a schedule replays and arms that differ
    only in ``random_p`` fire on nested replans), ``"first_n"`` (the first ``first_n`` replans,
    front-loading), ``"budget"`` (at most ``budget`` calls per episode, fired when this replan's
    ``budget_score`` -- ``"stac"`` or ``"dispersion"`` -- is at least the ``budget_quantile``
    quantile of the episode's scores so far: :func:`eve_gym.ops.triggers.budget_trigger`) and
    ``"dispersion"`` (FIPER-style spread of the K candidates within this replan >=
    ``dispersion_threshold``; no wait for the next replan). "random", "first_n", "always" and
    "dispersion" can fire at the reset's chunk (replan 0); "stac", "fixed_rate" and "budget" with
    the STAC score cannot. ``"fiper"`` (Römer et al. 2025, :mod:`eve_gym.ops.fiper`) fires when both FIPER
    scores, each averaged over the episode's last ``fiper_window`` replans, are at or above their calibrated
    thresholds ``fiper_thresholds = (ace, novelty)`` (:func:`eve_gym.ops.fiper.fiper_alarm`; ``eve-calibrate
    --fiper``); it can fire at replan 0. Scores are computed whatever the triggers, so the unsteered arm still
    records them for AUROC. Thresholds calibrated at one K do not transfer to another K (the MMD
    floor is ~2/K; the dispersion estimate is unbiased but noisier at small K).

    The dispersion score is :func:`eve_gym.ops.triggers.chunk_dispersion` (trace of the candidates'
    covariance) over the rows about to be executed, ``[action_offset, action_offset +
    n_action_steps)``, and the same ``action_dims`` as STAC. The action-chunk entropy ``ace``
    (:func:`eve_gym.ops.fiper.action_chunk_entropy`, Kozachenko-Leonenko, nats) is computed on the same
    rows and dims at every replan. The observation novelty ``novelty`` (:func:`eve_gym.ops.fiper.rnd_score`)
    is computed only when ``rnd = (target, predictor)`` and ``embed_fn`` (the policy's observation
    embedding, ``(B, O, D) obs_history -> (B, E)``) are given, on ``info["eve"]["chunk"]["obs_history"]``,
    the history this replan's candidates were sampled from; NaN otherwise.

    A reset scores nothing (no env step separates its candidates from the previous ones). A partial
    reset (``options["env_idx"]``) changes only the reset rows: the other envs keep their sums,
    counters, progress window and FIPER histories, and are not triggered again by it (their last trigger
    stands).

    Reads:
        info["eve"]["candidates"]["chunks"] (B, K, H, A); info["eve"]["chunk"]["obs_history"] (B, O, D) when
        ``embed_fn`` is given.
    Writes:
        info["eve"]["stac"]: ``score`` (B,) float (NaN on the first replan), ``_score`` (B,) bool,
        ``cumulative`` (B,) float, ``max_score`` (B,) float, ``triggered`` (B,) bool,
        ``num_triggers`` (B,) long, ``dispersion`` (B,) float (NaN where K < 2), ``ace`` (B,) float
        (NaN where K < 2), ``novelty`` (B,) float (NaN without ``rnd`` and ``embed_fn``).
        info["eve"]["timing"]["stac_s"].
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
        v0.2.0: "random", "first_n", "budget" and "dispersion" triggers; ``dispersion`` score in info.
        v0.3.0: "event" trigger (before the task's key event) and ``min_gap`` (refractory period).
        v0.4.0: one random-trigger generator per env row, seeded from the row's episode seed.
        v0.5.0: "fiper" trigger; ``ace`` and ``novelty`` scores in info.
    """

    def __init__(self, env: gym.Env, *, threshold: float, n_action_steps: int,
                 mode: str = "cumulative", gamma: float | str | None = None,
                 action_dims: Sequence[int] | None = None, triggers: Sequence[str] = ("stac",),
                 every: int = 4, progress_fn: Callable | None = None, progress_window: int = 3,
                 progress_min_delta: float = 0.005, random_p: float = 0.5, first_n: int = 6,
                 budget: int = 6, budget_quantile: float = 0.75, budget_score: str = "stac",
                 dispersion_threshold: float | None = None, action_offset: int | None = None,
                 event_fn: Callable | None = None, min_gap: int = 0, seed: int = 0,
                 fiper_thresholds: Sequence[float] | None = None, fiper_window: int = 3,
                 rnd: tuple[torch.nn.Module, torch.nn.Module] | None = None,
                 embed_fn: Callable[[torch.Tensor], torch.Tensor] | None = None) -> None:
        if threshold < 0:
            raise ValueError(f"`threshold` must be >= 0, got {threshold}")
        if mode not in ("cumulative", "per_step"):
            raise ValueError(f"`mode` must be 'cumulative' or 'per_step', got {mode!r}")
        bad = [t for t in triggers if t not in TRIGGERS]
        if bad or not triggers:
            raise ValueError(f"`triggers` must be a non-empty subset of {TRIGGERS}, got {tuple(triggers)}")
        if "progress" in triggers and progress_fn is None:
            raise ValueError("the 'progress' trigger needs `progress_fn(env) -> (B,) progress`")
        if "event" in triggers and event_fn is None:
            raise ValueError("the 'event' trigger needs `event_fn(env) -> (B,) bool` (the task's key event holds now)")
        if every < 1:
            raise ValueError(f"`every` must be >= 1, got {every}")
        if isinstance(min_gap, bool) or not isinstance(min_gap, int) or min_gap < 0:
            raise ValueError(f"`min_gap` must be an int >= 0, got {min_gap!r}")
        if not 0.0 <= random_p <= 1.0:
            raise ValueError(f"`random_p` must be in [0, 1], got {random_p}")
        if isinstance(first_n, bool) or not isinstance(first_n, int) or first_n < 0:
            raise ValueError(f"`first_n` must be an int >= 0, got {first_n!r}")
        if isinstance(budget, bool) or not isinstance(budget, int) or budget < 0:
            raise ValueError(f"`budget` must be an int >= 0, got {budget!r}")
        if not 0.0 <= budget_quantile <= 1.0:
            raise ValueError(f"`budget_quantile` must be in [0, 1], got {budget_quantile}")
        if budget_score not in BUDGET_SCORES:
            raise ValueError(f"`budget_score` must be one of {BUDGET_SCORES}, got {budget_score!r}")
        if "dispersion" in triggers and (dispersion_threshold is None or not dispersion_threshold >= 0):
            raise ValueError("the 'dispersion' trigger needs `dispersion_threshold` >= 0 (calibrate it with "
                             f"eve-calibrate), got {dispersion_threshold!r}")
        if (rnd is None) != (embed_fn is None):
            raise ValueError("`rnd` (target, predictor) and `embed_fn` (the policy's observation embedding) go "
                             "together: give both or neither")
        if isinstance(fiper_window, bool) or not isinstance(fiper_window, int) or fiper_window < 1:
            raise ValueError(f"`fiper_window` must be an int >= 1, got {fiper_window!r}")
        if "fiper" in triggers:
            _check_fiper(fiper_thresholds, rnd)
        if not env.has_wrapper_attr("num_candidates"):
            raise TypeError("STACMonitor must wrap a stack that contains CandidateSampling")
        for name in ("dispersion", "fiper"):
            if name in triggers and int(env.get_wrapper_attr("num_candidates")) < 2:
                raise ValueError(f"the {name!r} trigger needs `num_candidates` >= 2, got "
                                 f"{env.get_wrapper_attr('num_candidates')}")
        super().__init__(env)
        self.threshold, self.n_action_steps, self.mode = float(threshold), n_action_steps, mode
        self.gamma, self.action_dims, self.triggers = gamma, action_dims, tuple(triggers)
        self.every, self.progress_fn, self.event_fn, self.min_gap = every, progress_fn, event_fn, min_gap
        self.progress_window, self.progress_min_delta = progress_window, progress_min_delta
        self.random_p, self.first_n, self.budget = float(random_p), first_n, budget
        self.budget_quantile, self.budget_score = float(budget_quantile), budget_score
        self.dispersion_threshold = None if dispersion_threshold is None else float(dispersion_threshold)
        self.fiper_thresholds = None if fiper_thresholds is None else tuple(float(t) for t in fiper_thresholds)
        self.fiper_window, self.rnd, self.embed_fn = fiper_window, rnd, embed_fn
        if action_offset is None:
            action_offset = int(env.get_wrapper_attr("action_offset")) if env.has_wrapper_attr("action_offset") else 0
        self.action_offset = action_offset
        b = self.num_envs = int(getattr(env.unwrapped, "num_envs", 1))
        self.generators = [torch.Generator().manual_seed(self._random_seed(seed + i)) for i in range(b)]
        self.prev: torch.Tensor | None = None
        self.cumulative = torch.zeros(b)
        self.max_score = torch.full((b,), float("nan"))
        self.num_triggers = torch.zeros(b, dtype=torch.long)
        self.replan = torch.zeros(b, dtype=torch.long)
        self.has_prev = torch.zeros(b, dtype=torch.bool)
        self.progress: list[torch.Tensor] = []
        self.budget_used = torch.zeros(b, dtype=torch.long)
        self.budget_history: list[torch.Tensor] = []
        self.ace_history: list[torch.Tensor] = []
        self.novelty_history: list[torch.Tensor] = []
        self.last_fired = torch.full((b,), -(10**9), dtype=torch.long)

    @staticmethod
    def _random_seed(seed) -> int:
        """The random trigger's seed for episode seed ``seed`` (an int or a batched reset's array)."""
        return derive_seed(seed, RANDOM_STREAM)

    @property
    def generator(self) -> torch.Generator:
        """Row 0's random-trigger generator (the only one at B = 1)."""
        return self.generators[0]

    def reset(self, *, seed=None, options=None):
        idx = reset_index(options, self.num_envs)
        if seed is not None:
            seed_rows(self.generators, seed, idx, self._random_seed)
        obs, info = self.env.reset(seed=seed, options=options)
        self.cumulative[idx] = 0.0
        self.max_score[idx] = float("nan")
        self.num_triggers[idx] = 0
        self.budget_used[idx] = 0
        self.replan[idx] = 0
        self.last_fired[idx] = -(10**9)
        self.has_prev[idx] = False
        full = len(idx) == self.num_envs
        self.progress = [] if full else self._blank_rows(self.progress, idx)
        self.budget_history = [] if full else self._blank_rows(self.budget_history, idx)
        self.ace_history = [] if full else self._blank_rows(self.ace_history, idx)
        self.novelty_history = [] if full else self._blank_rows(self.novelty_history, idx)
        self._update(info, first=True, reset_idx=idx)
        return obs, info

    @staticmethod
    def _blank_rows(history: list[torch.Tensor], idx: torch.Tensor) -> list[torch.Tensor]:
        """``history`` (a list of (B,) per replan) with rows ``idx`` set to NaN (a partial reset)."""
        if not history:
            return history
        hist = torch.stack(history, 1)
        hist[idx] = float("nan")
        return list(hist.unbind(1))

    @staticmethod
    def _push(history: list[torch.Tensor], s: torch.Tensor, active: torch.Tensor, first: bool) -> torch.Tensor:
        """Appends this replan's scores ``s`` (B,) to ``history`` (NaN for inactive rows); returns it as (B, T).

        At a partial reset the reset rows' first score replaces their blanked last entry (no new replan for
        the other rows)."""
        s = torch.where(active, s, torch.full_like(s, float("nan")))
        if first and history and not bool(active.all()):
            history[-1] = torch.where(active, s, history[-1])
        else:
            history.append(s)
        return torch.stack(history, 1)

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
        elif not first and info["eve"].get("chunk", {}).get("idle") is not None:
            active = ~info["eve"]["chunk"]["idle"]  # ended rows waiting for their reset never trigger
        valid = self.has_prev & ~torch.as_tensor(first)
        if self.prev is not None and bool(valid.any()):
            s = stac_score(self.prev.float(), curr.float(), self.n_action_steps, gamma=self.gamma,
                           action_dims=self.action_dims)
            score = torch.where(valid, torch.as_tensor(s, dtype=torch.float32).reshape(b), score)
        self.cumulative = torch.where(valid, self.cumulative + score.nan_to_num(0.0), self.cumulative)
        self.max_score = torch.where(valid, torch.fmax(self.max_score, score), self.max_score)
        self.prev = curr.detach().clone()
        self.has_prev[:] = True
        dims = list(self.action_dims) if self.action_dims is not None else None
        rows = slice(self.action_offset, self.action_offset + self.n_action_steps)
        dispersion = chunk_dispersion(curr.float(), rows=rows, action_dims=dims).reshape(b)
        ace, novelty = self._fiper_scores(info, curr, rows, dims)
        masks = []
        if "stac" in self.triggers:
            m = (cumulative_trigger(self.cumulative, self.threshold) if self.mode == "cumulative"
                 else per_step_trigger(score, self.threshold))
            masks.append(m & valid)
        if "progress" in self.triggers:
            p = torch.as_tensor(per_row(self.progress_fn, self.env.unwrapped), dtype=torch.float32).reshape(b)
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
        if "random" in self.triggers:
            # one draw per env at every replan (the reset's included), from the env's own generator,
            # so the schedule depends only on (episode seed, replan index), whatever the other
            # triggers and the other rows do (a partial reset draws for the reset rows alone)
            fired = torch.zeros(b, dtype=torch.bool)
            for i in active.nonzero().reshape(-1).tolist():
                fired[i] = random_trigger(self.random_p, 1, self.generators[i])[0]
            masks.append(fired)
        if "first_n" in self.triggers:
            masks.append(first_n_trigger(self.replan, self.first_n))
        if "dispersion" in self.triggers:
            masks.append(per_step_trigger(dispersion, self.dispersion_threshold))
        if "event" in self.triggers:
            masks.append(~torch.as_tensor(per_row(self.event_fn, self.env.unwrapped), dtype=torch.bool).reshape(b))
        budget_mask = None
        if "budget" in self.triggers:
            s = score if self.budget_score == "stac" else dispersion
            hist = self._push(self.budget_history, s, active, first)
            s = torch.where(active, s, torch.full_like(s, float("nan")))
            budget_mask = budget_trigger(s, hist, self.budget_used, self.budget, self.budget_quantile) & active
            masks.append(budget_mask)
        if "fiper" in self.triggers:
            ace_hist = self._push(self.ace_history, ace, active, first)
            nov_hist = self._push(self.novelty_history, novelty, active, first)
            thr_ace, thr_nov = self.fiper_thresholds
            masks.append(fiper_alarm(ace_hist, nov_hist, thr_ace, thr_nov, self.fiper_window) & active)
        triggered = refractory(any_of(*masks) & active, self.replan, self.last_fired, self.min_gap)
        self.last_fired = torch.where(triggered, self.replan, self.last_fired)
        if budget_mask is not None:
            self.budget_used += (budget_mask & triggered).long()
        self.num_triggers += triggered.long()
        claim(info, STAC, {"score": score, "_score": valid, "cumulative": self.cumulative.clone(),
                           "max_score": self.max_score.clone(), "triggered": triggered,
                           "num_triggers": self.num_triggers.clone(), "dispersion": dispersion, "ace": ace,
                           "novelty": novelty},
              writer="STACMonitor")
        set_timing(info, "stac_s", time.perf_counter() - t0)

    def _fiper_scores(self, info: dict, curr: torch.Tensor, rows: slice, dims) -> tuple[torch.Tensor, torch.Tensor]:
        """(ace, novelty), each (B,) float: FIPER's two scores of this replan (NaN where not defined)."""
        b, k = curr.shape[:2]
        nan = torch.full((b,), float("nan"))
        ace = action_chunk_entropy(curr.float(), rows=rows, action_dims=dims).reshape(b) if k >= 2 else nan
        if self.rnd is None:
            return ace, nan.clone()
        with torch.no_grad():
            emb = torch.as_tensor(self.embed_fn(info["eve"][CHUNK]["obs_history"])).float().cpu()
        return ace, rnd_score(*self.rnd, emb.reshape(b, -1)).float().reshape(b)


def _check_fiper(thresholds, rnd) -> None:
    """The "fiper" trigger's arguments: two thresholds (not NaN) and an RND pair with its embedding."""
    fix = "calibrate them with `eve-calibrate --task <task> --fiper --write-checkpoint`"
    if thresholds is None or len(thresholds) != 2 or any(math.isnan(float(t)) for t in thresholds):
        raise ValueError(f"the 'fiper' trigger needs `fiper_thresholds` = (ace, novelty) ({fix}), got {thresholds!r}")
    if rnd is None:
        raise ValueError(f"the 'fiper' trigger needs `rnd` = (target, predictor) and `embed_fn` ({fix})")
