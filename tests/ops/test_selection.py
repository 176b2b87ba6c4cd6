"""Tests for eve_gym.ops.selection: cosine farthest-point diversity and its legible variant."""

from __future__ import annotations

import numpy as np
import pytest

from eve_gym.ops.selection import select_diverse, select_legible

# Four 2-D "chunks" on the unit circle plus a near-duplicate of the first.
CHUNKS = np.array([[[1.0, 0.0]], [[0.0, 1.0]], [[-1.0, 0.0]], [[0.0, -1.0]], [[0.99, 0.1]]], np.float32)


def test_select_diverse_pinned_example() -> None:
    # mean = (0.198, 0.02): farthest (cosine) from it is index 2, (-1, 0); then its antipode 0
    # (distance 2); then 1 and 3 tie at distance 1 from both, lowest index wins; 4 is last.
    assert select_diverse(CHUNKS, 5).tolist() == [2, 0, 1, 3, 4]
    assert select_diverse(CHUNKS, 3).tolist() == [2, 0, 1]


@pytest.mark.parametrize(
    ("seed_index", "expected"), [("first", [0, 2, 1]), (3, [3, 1, 0]), ("farthest_from_mean", [2, 0, 1])]
)
def test_select_diverse_seed_rules(seed_index, expected) -> None:
    assert select_diverse(CHUNKS, 3, seed_index=seed_index).tolist() == expected


def test_select_diverse_is_deterministic_and_unique() -> None:
    chunks = np.random.default_rng(0).normal(size=(40, 16, 7))
    first = select_diverse(chunks, 5)
    assert first.tolist() == select_diverse(chunks, 5).tolist() and len(set(first.tolist())) == 5
    assert first.dtype == np.int64


def test_select_diverse_handles_duplicates_and_zeros() -> None:
    chunks = np.zeros((3, 2, 2))
    assert select_diverse(chunks, 3).tolist() == [0, 1, 2]


@pytest.mark.parametrize(("n", "seed_index"), [(6, "farthest_from_mean"), (0, "first"), (2, 5), (2, "middle")])
def test_select_diverse_rejects_bad_arguments(n, seed_index) -> None:
    with pytest.raises(ValueError, match="`n`|`seed_index`"):
        select_diverse(CHUNKS, n, seed_index=seed_index)


def test_select_legible_skips_candidates_whose_ends_collide() -> None:
    order = select_diverse(CHUNKS, 5).tolist()  # [2, 0, 1, 3, 4]
    ends = np.array([[0.0, 0.0], [0.0, 40.0], [0.0, 5.0], [40.0, 0.0], [80.0, 0.0]])  # 2's end is 5 px from 0's
    assert select_legible(CHUNKS, 3, ends, min_separation_px=20).tolist() == [2, 1, 3]
    assert select_legible(CHUNKS, 3, ends, min_separation_px=0).tolist() == order[:3]
    # too few far-apart candidates: the skipped ones fill up, in the diversity order
    assert select_legible(CHUNKS, 5, ends, min_separation_px=20).tolist() == [2, 1, 3, 4, 0]
