"""OracleVerifier: answers the Pivot and Primitive questions from privileged simulator state.

This is NOT a zero-shot VLM: it reads the simulator's true object, goal and gripper state, and it
exists so that the whole EVE loop runs end to end offline and so that verifier accuracy can be
mapped to success (``error_rate``, ``noise_std``). Every name, log line and record says "oracle".

Phase-aware scoring. The task adapter turns the state into the current waypoint and the wanted
gripper command (``TaskAdapter.oracle``): pre-grasp pose above the object, descent, closing,
carrying to the goal, placing/releasing (pushing tasks: reposition behind the cube, push). The
panda ``pd_ee_delta_pos`` controller cannot rotate, so yaw alignment does not apply to it.

* ``mode="pivot"`` (generator-conditioned): draws the same ``num_paths`` diverse candidates the
  Pivot verifier would draw and picks the one whose *whole* decoded path best approaches the
  waypoint (later rows weigh more), penalising wrong gripper commands and, before the grasp,
  paths that sweep through the object's height away from it (the pilot's "push the cube across
  the table" failure).
* ``mode="primitive"`` (generator-agnostic): picks the nudge or gripper primitive that most
  reduces the same task error, or "none" when none improves it by at least ``min_improvement_m``.
"""
from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Literal

import numpy as np

from eve_gym.ops.selection import select_diverse
from eve_gym.seeding import numpy_generator
from eve_gym.verifiers.base import VerifierInput, VerifierOutput, abstain, timed
from eve_gym.verifiers.pivot import path_colours
from eve_gym.verifiers.primitive import PRIMITIVES, primitive_displacement

__all__ = ["OracleVerifier", "pivot_costs", "primitive_costs"]

logger = logging.getLogger(__name__)

GRIPPER_PENALTY_M = 0.05
"""A fully wrong gripper command costs as much as ending 5 cm from the waypoint."""


def pivot_costs(paths: np.ndarray, grip_cmds: np.ndarray | None, target: np.ndarray, want: float | None,
                phase: str, state: dict) -> np.ndarray:
    """Cost (N,) of N decoded paths (N, P, 3) against the waypoint; lower is better.

    Example:
        >>> p = np.stack([np.linspace([0, 0, 0], [0, 0, 1], 3), np.zeros((3, 3))])
        >>> pivot_costs(p, None, np.array([0, 0, 1.0]), None, "carry", {}).round(3).tolist()
        [0.083, 1.0]
    """
    p = len(paths[0])
    w = np.linspace(0.2, 1.0, p - 1) if p > 1 else np.ones(1)
    d = np.linalg.norm(paths[:, 1:] - target, axis=-1) if p > 1 else np.linalg.norm(paths - target, axis=-1)
    cost = (d * w).sum(1) / w.sum()
    if want is not None and grip_cmds is not None:
        cost = cost + GRIPPER_PENALTY_M * (np.sign(grip_cmds) != np.sign(want)).mean(1)
    if phase == "pre-grasp" and "obj" in state:
        obj, half = state["obj"], state.get("half_size", 0.02)
        xy = np.linalg.norm(paths[:, 1:, :2] - obj[:2], axis=-1)
        low = (paths[:, 1:, 2] < obj[2] + 1.5 * half) & (xy > 0.015) & (xy < 0.08)
        cost = cost + GRIPPER_PENALTY_M * low.mean(1)
    return cost


def primitive_costs(tcp: np.ndarray, extrinsic_cv: np.ndarray, target: np.ndarray, want: float | None,
                    gripper_open: bool | None, magnitude_m: float,
                    none_pos: np.ndarray | None = None) -> dict[str, float]:
    """Task error after each primitive and after ``"none"`` (abstaining), for the primitive oracle.

    A primitive's reference replaces the chunk's motion: it ends at ``tcp + displacement``. Abstaining
    leaves the chunk to the policy: it ends at ``none_pos``, the nominal chunk's decoded TCP after the
    executed rows, or at ``tcp`` (the arm standing still) when None.

    Example:
        >>> E = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0.5], [1, 0, 0, 0.3]])  # looks along world +x
        >>> tgt = np.array([0.0, 0.1, 0.0])
        >>> c = primitive_costs(np.zeros(3), E, tgt, None, None, 0.05)
        >>> min(c, key=c.get), round(c["none"], 3)
        ('Nudge Left', 0.1)
        >>> c = primitive_costs(np.zeros(3), E, tgt, None, None, 0.05, none_pos=tgt)  # the policy gets there
        >>> min(c, key=c.get), round(c["none"], 3)
        ('none', 0.0)
    """
    def grip_cost(open_now: bool | None) -> float:
        if want is None or open_now is None:
            return 0.0
        return GRIPPER_PENALTY_M * float(open_now != (want > 0))

    stay = tcp if none_pos is None else np.asarray(none_pos, np.float64)
    out = {"none": float(np.linalg.norm(stay - target)) + grip_cost(gripper_open)}
    for name in PRIMITIVES:
        disp, grip = primitive_displacement(name, extrinsic_cv, magnitude_m)
        open_after = gripper_open if grip is None else grip > 0
        out[name] = float(np.linalg.norm(tcp + disp - target)) + grip_cost(open_after)
    return out


class OracleVerifier:
    """Privileged-state verifier, the offline default (see the module docstring).

    Args:
        mode: "pivot" (choose among drawn candidates) or "primitive" (choose a recovery primitive).
        target_fn: state dict -> (waypoint (3,), gripper +1 / -1 / None, phase); normally
            ``TaskAdapter.oracle``.
        num_paths: candidates drawn (pivot), as the Pivot verifier would.
        camera: the camera whose frame defines the primitives' directions.
        magnitude_m: primitive nudge length.
        error_rate: probability of answering uniformly at random among the options (incl. "none").
        noise_std: Gaussian noise (metres) on every option's cost.
        min_improvement_m: primitive mode answers "none" unless the best primitive improves the
            task error by this much.
        primitive_baseline: what the primitive mode compares a primitive with: ``"stay"`` (the
            default: the task error now, as if abstaining held the arm still) or ``"nominal"`` (the
            task error where the nominal chunk, candidate 0, takes the TCP over the rows executed
            next, decoded as the Pivot's paths are: where the arm goes when the verifier abstains).
            A nudge's reference replaces the chunk's motion by a 5 cm move, so against a policy that
            covers more than that per chunk toward the waypoint, ``"stay"`` answers a nudge that
            brakes it (docs/results/diagnosis/pixel_primitive.md); ``"nominal"`` speaks only where
            the primitive beats the policy's own chunk by ``min_improvement_m``.
        pivot_margin_m: pivot mode answers "none" (keep the policy's own chunk) unless the best drawn
            path's cost beats the nominal chunk's (candidate 0) by this much; 0 (the default) never
            compares with the nominal. The Pivot counterpart of ``min_improvement_m``: a verifier
            that only speaks when it sees a clearly better plan does not disturb a phase that is
            going well.
        seed: seeds the error / noise generator until the first :meth:`reseed`; in a stack,
            :class:`~eve_gym.wrappers.VerifierEnsemble` calls ``reseed(seed)`` at every
            ``reset(seed=...)``, so the random answers are a function of the episode seed alone
            (stream ``"oracle-<mode>"``, :mod:`eve_gym.seeding`).

    Example:
        >>> import numpy as np
        >>> from eve_gym.verifiers.base import VerifierInput, verify
        >>> tf = lambda s: (np.array([0.0, 0.0, 0.1]), None, "carry")
        >>> paths = np.stack([np.linspace([0, 0, 0], [0, 0, z], 5) for z in (0.1, -0.1, 0.0)])
        >>> inp = VerifierInput("", {}, {}, np.zeros(7), "pd_ee_delta_pos", -np.ones(4), np.ones(4),
        ...                     candidates=np.zeros((3, 4, 4), np.float32), paths=paths, state={})
        >>> out = verify(OracleVerifier("pivot", target_fn=tf, num_paths=3), inp)
        >>> out.verifier, out.choice
        ('oracle-pivot', 0)
    """

    uses_candidates: bool
    uses_images = False  # it reads the privileged state, the decoded paths and the camera's extrinsics

    def __init__(self, mode: Literal["pivot", "primitive"], *, target_fn: Callable, num_paths: int = 5,
                 camera: str = "base_camera", magnitude_m: float = 0.05, error_rate: float = 0.0,
                 noise_std: float = 0.0, min_improvement_m: float = 0.005, pivot_margin_m: float = 0.0,
                 primitive_baseline: Literal["stay", "nominal"] = "stay", seed: int = 0) -> None:
        if mode not in ("pivot", "primitive"):
            raise ValueError(f"`mode` must be 'pivot' or 'primitive', got {mode!r}")
        if not 0.0 <= error_rate <= 1.0:
            raise ValueError(f"`error_rate` must be in [0, 1], got {error_rate}")
        if noise_std < 0 or magnitude_m <= 0 or num_paths < 1:
            raise ValueError("`noise_std` must be >= 0, `magnitude_m` > 0 and `num_paths` >= 1")
        if pivot_margin_m < 0:
            raise ValueError(f"`pivot_margin_m` must be >= 0, got {pivot_margin_m}")
        if primitive_baseline not in ("stay", "nominal"):
            raise ValueError(f"`primitive_baseline` must be 'stay' or 'nominal', got {primitive_baseline!r}")
        self.primitive_baseline = primitive_baseline
        self.mode, self.target_fn, self.num_paths, self.camera = mode, target_fn, num_paths, camera
        self.magnitude_m, self.error_rate, self.noise_std = magnitude_m, error_rate, noise_std
        self.min_improvement_m, self.pivot_margin_m = min_improvement_m, pivot_margin_m
        self.name = f"oracle-{mode}"
        self.uses_candidates = mode == "pivot"
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        """Re-seeds the error / noise generator from the episode seed (stream ``self.name``)."""
        self.rng = numpy_generator(seed, self.name)

    async def averify(self, inp: VerifierInput) -> VerifierOutput:
        return await timed(self._verify(inp))

    async def _verify(self, inp: VerifierInput) -> VerifierOutput:
        try:
            target, want, phase = self.target_fn(inp.state)
            return self._pivot(inp, target, want, phase) if self.mode == "pivot" else \
                self._primitive(inp, target, want)
        except (KeyError, ValueError, TypeError) as e:
            return abstain(self.name, "error", error=f"oracle could not score: {type(e).__name__}: {e}")

    def _pick(self, costs: np.ndarray) -> int:
        """Index of the chosen option (the last option is 'none' where offered)."""
        if self.noise_std > 0:
            costs = costs + self.rng.normal(0.0, self.noise_std, costs.shape)
        if self.error_rate > 0 and self.rng.random() < self.error_rate:
            return int(self.rng.integers(len(costs)))
        return int(np.nanargmin(costs))

    def _pivot(self, inp: VerifierInput, target, want, phase) -> VerifierOutput:
        if inp.candidates is None or inp.paths is None:
            return abstain(self.name, "error", error="oracle-pivot needs candidates and decoded paths")
        n = min(self.num_paths, len(inp.candidates))
        drawn = select_diverse(inp.candidates, n)
        off = int(inp.meta.get("action_offset", 0))
        grips = None if inp.gripper_index is None else inp.candidates[drawn, off:, inp.gripper_index]
        costs = pivot_costs(inp.paths[drawn], grips, np.asarray(target), want, phase, inp.state)
        # "none" is offered but never best without an error, unless gated on the nominal chunk
        none_cost = np.inf
        if self.pivot_margin_m > 0:
            ngrip = None if grips is None else inp.candidates[:1, off:, inp.gripper_index]
            nominal = float(pivot_costs(inp.paths[:1], ngrip, np.asarray(target), want, phase, inp.state)[0])
            none_cost = nominal - self.pivot_margin_m
        options = np.append(costs, none_cost)
        k = self._pick(options)
        colours = path_colours(n) if n <= 7 else [f"candidate {int(i)}" for i in drawn]
        reason = f"oracle: phase {phase}, path costs (m) " + ", ".join(
            f"{c}={v:.3f}" for c, v in zip(colours, costs))
        if np.isfinite(none_cost):
            reason += f", nominal={none_cost + self.pivot_margin_m:.3f}"
        if k == n:
            return abstain(self.name, "abstain", reasoning=reason, raw_reply="oracle chose none")
        return VerifierOutput(self.name, inp.candidates[drawn[k]].astype(np.float32), choice=int(drawn[k]),
                              choice_label=colours[k], reasoning=reason, raw_reply=f"oracle chose {colours[k]}")

    def _primitive(self, inp: VerifierInput, target, want) -> VerifierOutput:
        if inp.primitive_mapper is None:
            return abstain(self.name, "error", error="no primitive mapper")
        extr = inp.camera_params[self.camera]["extrinsic_cv"]
        none_pos = None
        if self.primitive_baseline == "nominal":
            if inp.paths is None or len(inp.paths) == 0:
                return abstain(self.name, "error", error="oracle-primitive (baseline nominal) needs decoded paths")
            nominal = np.asarray(inp.paths[0], np.float64)
            none_pos = nominal[min(int(inp.meta.get("n_action_steps", len(nominal) - 1)), len(nominal) - 1)]
        costs = primitive_costs(inp.tcp_pose[:3], extr, np.asarray(target), want,
                                inp.state.get("gripper_open"), self.magnitude_m, none_pos=none_pos)
        h = int(inp.meta.get("chunk_size", inp.candidates.shape[1] if inp.candidates is not None else 16))
        mobile = getattr(inp.primitive_mapper, "mobile_displacements", None)
        if mobile is not None:  # a mobile base (Fetch): base / torso primitives, scored by their modelled TCP motion
            tcp, tgt = np.asarray(inp.tcp_pose[:3], np.float64), np.asarray(target, np.float64)
            stay = tcp if none_pos is None else none_pos
            grip0 = costs["none"] - float(np.linalg.norm(stay - tgt))
            costs.update({k: float(np.linalg.norm(tcp + d - tgt)) + grip0 for k, d in mobile(h).items()})
        names = list(costs)
        values = np.array([costs[n] for n in names])
        best = int(np.argmin(values))
        if values[best] > costs["none"] - self.min_improvement_m:
            values[best] = np.inf if names[best] != "none" else values[best]
            k_default = 0  # "none"
        else:
            k_default = best
        k = self._pick(values) if (self.error_rate > 0 or self.noise_std > 0) else k_default
        name = names[k]
        reason = f"oracle: task error {costs['none']:.3f} m; best {names[best]} -> {costs[names[best]]:.3f} m"
        if name == "none":
            return abstain(self.name, "abstain", reasoning=reason, raw_reply="oracle chose none")
        if name in PRIMITIVES:
            disp, grip = primitive_displacement(name, extr, self.magnitude_m)
            traj, mask = inp.primitive_mapper(disp, grip, h)
        else:
            traj, mask = inp.primitive_mapper.mobile(name, h)
        return VerifierOutput(self.name, np.asarray(traj, np.float32), mask=np.asarray(mask, bool),
                              choice=names.index(name) - 1, choice_label=name, reasoning=reason,
                              raw_reply=f"oracle chose {name}")
