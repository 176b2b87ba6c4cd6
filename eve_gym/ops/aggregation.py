"""Weighted interpolation of the verifiers' answers into one reference chunk and its mask.

The EVE ensemble steers the base policy toward one reference trajectory built from every
verifier that answered (paper Sec. "Verifier ensemble", weights Pivot:Primitive such as 0.3:0.7
for SimplerEnv, 1:1 for MS-HAB). For each entry (h, a) of the (H, A) chunk:

1. Keep the outputs that did not abstain and have weight w_j > 0 (`weights[verifier]`).
2. Each such output covers the entries its mask marks (no mask = all): m_j[h, a] in {0, 1}.
3. reference[h, a] = sum_j w_j m_j[h, a] T_j[h, a] / sum_j w_j m_j[h, a]: the weights are
   renormalised per entry over the verifiers that define it, so abstentions drop out and a
   primitive that defines only the arm's position dims steers only those.
4. Entries no verifier defines take `nominal[h, a]` when given (mask True), else stay masked out
   (mask False, value 0).
5. If no output contributes at all, the result is (None, None): the ensemble falls back to the
   base policy, even when `nominal` is given.

Example:
    >>> import numpy as np
    >>> from eve_gym.verifiers.base import VerifierOutput
    >>> pivot = VerifierOutput("pivot", np.full((2, 3), 1.0, np.float32), choice=4)
    >>> mask = np.array([[True, True, False]] * 2)
    >>> prim = VerifierOutput("primitive", np.full((2, 3), 2.0, np.float32), mask=mask, choice=0)
    >>> ref, ref_mask = aggregate([pivot, prim], {"pivot": 0.3, "primitive": 0.7})
    >>> [round(float(v), 2) for v in ref[0]], bool(ref_mask.all())
    ([1.7, 1.7, 1.0], True)
    >>> aggregate([VerifierOutput("pivot", None)], {"pivot": 1.0})
    (None, None)

Change logs:
    0.1.0: first version.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np

__all__ = ["aggregate"]


class _Output(Protocol):
    """What :func:`aggregate` reads of a verifier's output (:class:`eve_gym.verifiers.base.VerifierOutput`):
    the maths stays below the verifiers, which import it."""

    verifier: str
    trajectory: Any
    mask: Any
    abstained: bool


def _weight(weights: Mapping[str, float], name: str) -> float:
    if name not in weights:
        raise ValueError(f"`weights` has no entry for verifier {name!r}; got {sorted(weights)}")
    w = float(weights[name])
    if not np.isfinite(w) or w < 0:
        raise ValueError(f"`weights[{name!r}]` must be finite and >= 0, got {w}")
    return w


def aggregate(
    outputs: Sequence[_Output],
    weights: Mapping[str, float],
    *,
    nominal: np.ndarray | None = None,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Blend the non-abstaining outputs into one reference (see the module docstring).

    Args:
        outputs: one `VerifierOutput` per verifier called for this env.
        weights: verifier name -> weight >= 0; every non-abstaining output's name must appear.
        nominal: (H, A) chunk for entries no verifier defines, or None to mask them out.

    Returns:
        (reference (H, A) float32, mask (H, A) bool), or (None, None) when nothing contributes.
    """
    live = [o for o in outputs if not o.abstained]
    shapes = {np.shape(o.trajectory) for o in live}
    if len(shapes) > 1:
        raise ValueError(f"verifier trajectories must share one (H, A) shape, got {sorted(shapes)}")
    num = den = None
    for out in live:
        w = _weight(weights, out.verifier)
        if w == 0.0:
            continue
        traj = np.asarray(out.trajectory, dtype=np.float64)
        if traj.ndim != 2:
            raise ValueError(f"{out.verifier!r} trajectory must be (H, A), got shape {traj.shape}")
        cover = np.ones(traj.shape, bool) if out.mask is None else np.asarray(out.mask, bool)
        if cover.shape != traj.shape:
            raise ValueError(
                f"{out.verifier!r} mask shape {cover.shape} differs from its trajectory {traj.shape}"
            )
        if num is None:
            num, den = np.zeros(traj.shape), np.zeros(traj.shape)
        num += w * np.where(cover, traj, 0.0)
        den += w * cover
    if num is None or not (den > 0).any():
        return None, None
    defined = den > 0
    reference = np.where(defined, num / np.where(defined, den, 1.0), 0.0)
    if nominal is not None:
        nominal = np.asarray(nominal, dtype=np.float64)
        if nominal.shape != reference.shape:
            raise ValueError(f"`nominal` must have shape {reference.shape}, got {nominal.shape}")
        return np.where(defined, reference, nominal).astype(np.float32), np.ones(reference.shape, bool)
    return reference.astype(np.float32), defined
