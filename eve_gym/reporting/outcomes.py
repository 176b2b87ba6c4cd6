"""An episode's outcome label: its MS-HAB failure label, ``"error"`` for a crash, and their order.

Shared by the tables (:mod:`eve_gym.reporting.report`), the Sankey diagrams (:mod:`eve_gym.reporting.sankey`)
and the HTML report.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from eve_gym.ops.failure_modes import ALL_LABELS, SUCCESS_LABELS
from eve_gym.runs import EpisodeRecord

__all__ = ["ERROR_LABEL", "is_success", "label_is_success", "label_order", "outcome_label"]

ERROR_LABEL = "error"
"""The outcome label of a crashed episode."""


def is_success(record: EpisodeRecord | dict[str, Any]) -> bool:
    """``success_once``, and False for a crashed episode (which the counts leave out anyway)."""
    return bool(record["success_once"]) and not record.get("error")


def outcome_label(record: EpisodeRecord | dict[str, Any]) -> str:
    """The record's ``failure_label``, or ``"error"`` if the episode crashed."""
    return ERROR_LABEL if record.get("error") else str(record["failure_label"])


def label_is_success(label: str) -> bool:
    """Whether an outcome label is a success: a success label of :mod:`eve_gym.ops.failure_modes`,
    or, for a label it does not know, one that mentions "success" and not "fail".

    Example:
        >>> label_is_success("success_then_drop"), label_is_success("error"), label_is_success("success")
        (True, False, True)
    """
    if label in SUCCESS_LABELS:
        return True
    if label in ALL_LABELS or label == ERROR_LABEL:
        return False
    lower = label.lower()
    return "success" in lower and "fail" not in lower


def label_order(totals: Mapping[str, int]) -> list[str]:
    """Labels with successes first, then failures, then crashes; each by count (descending), then name.

    Example:
        >>> label_order({"drop_failure": 3, "error": 5, "winding_success": 1})
        ['winding_success', 'drop_failure', 'error']
    """

    def rank(label: str) -> tuple[int, int, str]:
        group = 0 if label_is_success(label) else 2 if label == ERROR_LABEL else 1
        return group, -totals[label], label

    return sorted(totals, key=rank)
