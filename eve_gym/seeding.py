"""Per-episode seeding: every random stream of a stack is a function of the episode seed alone.

The rule (README "Seeded"): episode ``i`` of an evaluation runs ``reset(seed=seed + i)``, and every
component that draws random numbers re-seeds its generator from that seed at that reset, so an
episode's draws do not depend on which episodes ran before it in the same process. Sharding,
resuming, ``--workers`` and the order of episodes therefore cannot change a record.

* Wrappers re-seed their own ``torch.Generator`` / ``numpy`` generator in ``reset(seed=...)``
  (CandidateSampling, GuidedIncorporation, ActionShift, SceneShift). A new wrapper with a random
  draw (for example a random trigger) does the same, with its own stream name::

      def reset(self, *, seed=None, options=None):
          if seed is not None:
              self.rng = numpy_generator(seed, "random-trigger")

* Components that are not wrappers (verifiers) implement :class:`Reseedable` (``reseed(seed)``);
  the wrapper that holds them calls :func:`reseed_all` in its ``reset(seed=...)``
  (:class:`~eve_gym.wrappers.VerifierEnsemble` does this for its verifiers).

Streams are separated by *name* (:func:`derive_seed`), not by magic offsets, so two components never
share a stream by accident. Arms do not enter the seed: two arms of a paired evaluation draw the same
numbers (common random numbers) until their behaviour differs.

Example:
    >>> derive_seed(1000, "oracle-pivot") == derive_seed(1000, "oracle-pivot")
    True
    >>> derive_seed(1000, "oracle-pivot") != derive_seed(1000, "oracle-primitive")
    True
    >>> a, b = numpy_generator(7, "x"), numpy_generator(7, "x")
    >>> float(a.random()) == float(b.random())
    True
"""
from __future__ import annotations

import zlib
from collections.abc import Iterable
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Reseedable", "derive_seed", "episode_seed", "numpy_generator", "reseed_all"]


@runtime_checkable
class Reseedable(Protocol):
    """A component with its own random stream, re-seeded at every episode reset."""

    def reseed(self, seed: int) -> None:
        """Re-seeds every generator of the component from ``seed`` (the episode seed)."""


def episode_seed(seed: Any) -> int:
    """The episode seed as a Python int: accepts an int, a numpy / torch scalar or a 1-element array.

    A batched reset's seed (one per env) is reduced to its first element, as ManiSkill does.

    Raises:
        TypeError: if ``seed`` is not an integer (or an array of them).

    Example:
        >>> episode_seed(3), episode_seed(np.array([5, 6]))
        (3, 5)
    """
    arr = np.asarray(seed.cpu() if hasattr(seed, "cpu") else seed).reshape(-1)
    if arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"`seed` must be an int or an array of ints, got {seed!r}")
    return int(arr[0])


def derive_seed(seed: Any, stream: str) -> int:
    """A 63-bit seed for the random stream named ``stream`` of the episode with seed ``seed``.

    A pure function of ``(seed, stream)`` (``numpy.random.SeedSequence`` over the seed and the
    CRC-32 of the name), stable across processes and Python versions (no ``hash()``).
    """
    s = episode_seed(seed)
    if s < 0:
        raise ValueError(f"`seed` must be >= 0, got {s}")
    state = np.random.SeedSequence([s, zlib.crc32(stream.encode("utf-8"))]).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1]))


def numpy_generator(seed: Any, stream: str) -> np.random.Generator:
    """A fresh ``numpy`` generator for stream ``stream`` of the episode with seed ``seed``."""
    return np.random.default_rng(derive_seed(seed, stream))


def reseed_all(components: Iterable[Any], seed: Any) -> int:
    """Calls ``reseed(seed)`` on every component that has it; returns how many were re-seeded."""
    n = 0
    for c in components:
        if isinstance(c, Reseedable):
            c.reseed(episode_seed(seed))
            n += 1
    return n
