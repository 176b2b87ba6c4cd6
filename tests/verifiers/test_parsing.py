"""Tests for eve_gym.verifiers.parsing: JSON extraction and choice validation."""

from __future__ import annotations

import pytest

from eve_gym.verifiers.parsing import parse_json_reply, validate_choice

OBJ = {"reasoning": "the red path reaches the cube", "chosen_trajectory": "red"}
J = '{"reasoning": "the red path reaches the cube", "chosen_trajectory": "red"}'
TRAILING = J[:-1] + ",}"
SINGLE_QUOTED = J.replace('"', "'")


@pytest.mark.parametrize(
    ("text", "status"),
    [
        (J, "ok"),
        (f"  \n{J}\n", "ok"),
        (f"```json\n{J}\n```", "ok"),
        (f"Answer:\n```\n{J}\n```\nDone.", "ok"),
        (f"I looked {{carefully}}. {J} Thanks", "ok"),
        (f'<think>maybe {{"chosen_trajectory": "blue"}}</think>{J}', "ok"),
        (TRAILING, "repaired"),
        (f"Sure: {SINGLE_QUOTED}", "repaired"),
        (f"```json\n{TRAILING[:-1]}\n```", "repaired"),
    ],
)
def test_parse_json_reply_extracts_object(text: str, status: str) -> None:
    assert parse_json_reply(text) == (OBJ, status)


def test_parse_json_reply_takes_last_object_in_prose() -> None:
    text = 'First idea: {"chosen_trajectory": "blue"}. On reflection: {"chosen_trajectory": "red"}'
    assert parse_json_reply(text) == ({"chosen_trajectory": "red"}, "ok")


@pytest.mark.parametrize("text", [None, "", "   ", "I cannot tell.", "[1, 2, 3]", '"red"', "{the red one"])
def test_parse_json_reply_fails_without_object(text: str | None) -> None:
    assert parse_json_reply(text) == (None, "failed")


@pytest.mark.parametrize(
    ("value", "expected"),
    [("red", "red"), (" RED ", "red"), ('"Red".', "red"), ("nudge  left", "Nudge Left"), ("NONE", "none")],
)
def test_validate_choice_is_case_and_whitespace_insensitive(value: str, expected: str) -> None:
    assert validate_choice(value, ["red", "blue", "Nudge Left", "none"]) == expected


@pytest.mark.parametrize("value", ["purple", "", None, 3, ["red"], "red path"])
def test_validate_choice_rejects_other_values(value: object) -> None:
    assert validate_choice(value, ["red", "blue", "none"]) is None
