"""Tests for eve_gym.ops.incorporation.shift_reference (the reference hold)."""

from __future__ import annotations

import pytest
import torch

from eve_gym.ops.incorporation import shift_reference


def test_shift_reference_moves_rows_by_the_executed_steps_and_leaves_the_tail_undefined():
    ref = torch.arange(12.0).reshape(1, 6, 2)
    mask = torch.ones(1, 6, 2, dtype=torch.bool)
    mask[0, 4, 1] = False  # a per-entry mask moves with its row
    out, m = shift_reference(ref, mask, 2)
    torch.testing.assert_close(out[0, :4], ref[0, 2:], rtol=0, atol=0)
    assert torch.isnan(out[0, 4:]).all()
    assert m[0, :, 0].tolist() == [True, True, True, True, False, False]
    assert m[0, :, 1].tolist() == [True, True, False, True, False, False]
    assert ref[0, 0, 0] == 0.0 and mask.all(dim=-1).sum() == 5  # the inputs are not modified


@pytest.mark.parametrize("steps", [6, 9])
def test_shift_reference_past_the_horizon_leaves_nothing(steps):
    out, m = shift_reference(torch.ones(2, 6, 3), torch.ones(2, 6, 3, dtype=torch.bool), steps)
    assert not m.any() and torch.isnan(out).all()


def test_shift_reference_zero_steps_is_the_identity_and_negative_steps_raise():
    ref, mask = torch.randn(1, 4, 2), torch.rand(1, 4, 2) > 0.5
    out, m = shift_reference(ref, mask, 0)
    torch.testing.assert_close(out, ref, rtol=0, atol=0)
    assert torch.equal(m, mask)
    with pytest.raises(ValueError, match="`steps` must be >= 0, got -1"):
        shift_reference(ref, mask, -1)
