"""Turn a VLM's reply text into a JSON object, and match a chosen option against the valid ones.

VLMs asked for "one JSON object and nothing else" still wrap it in markdown fences, put prose
around it, think aloud first (`<think>...</think>`), or leave trailing commas. `parse_json_reply`
tries, in order:

1. the whole reply (think blocks and one enclosing fence removed) as strict JSON -> "ok";
2. every fenced block, then every `{` in the reply, decoded strictly with
   `json.JSONDecoder.raw_decode`; the last object found wins, because the prompts ask the model
   to *conclude* with the JSON -> "ok" (the JSON itself was valid, only its packaging was not);
3. `json_repair` on the fenced block or the text from the first `{` (trailing commas, missing
   quotes or braces) -> "repaired";
4. otherwise (None, "failed").

Only dicts count: a bare list, number or string is "failed".

Example:
    >>> parse_json_reply('{"chosen_trajectory": "red"}')
    ({'chosen_trajectory': 'red'}, 'ok')
    >>> parse_json_reply('Sure!\\n```json\\n{"chosen_trajectory": "blue"}\\n```')
    ({'chosen_trajectory': 'blue'}, 'ok')
    >>> parse_json_reply('{"chosen_trajectory": "cyan",}')
    ({'chosen_trajectory': 'cyan'}, 'repaired')
    >>> parse_json_reply('I cannot tell from this image.')
    (None, 'failed')
    >>> validate_choice("  nudge   LEFT ", ["Nudge Left", "Nudge Right"])
    'Nudge Left'
    >>> validate_choice("purple", ["red", "blue"]) is None
    True

Change logs:
    0.1.0: first version.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Iterable
from typing import Any, Literal

import json_repair

__all__ = ["normalise_label", "parse_json_reply", "validate_choice"]

logger = logging.getLogger(__name__)

_THINK = re.compile(r"<think>.*?</think>", re.DOTALL | re.IGNORECASE)
_FENCE = re.compile(r"```(?:json|JSON)?\s*\n?(.*?)```", re.DOTALL)
_DECODER = json.JSONDecoder()


def _strict(text: str) -> dict[str, Any] | None:
    try:
        value = json.loads(text)
    except (json.JSONDecodeError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def _last_embedded_object(text: str) -> dict[str, Any] | None:
    """The last top-level `{...}` in `text` that decodes strictly as a dict."""
    found, pos = None, text.find("{")
    while pos != -1:
        try:
            value, end = _DECODER.raw_decode(text, pos)
        except json.JSONDecodeError:
            pos = text.find("{", pos + 1)
            continue
        if isinstance(value, dict):
            found = value
            pos = text.find("{", end)
        else:
            pos = text.find("{", pos + 1)
    return found


def _repair(text: str) -> dict[str, Any] | None:
    try:
        value = json_repair.repair_json(text, return_objects=True)
    except Exception:  # noqa: BLE001 - json_repair raises assorted errors on garbage input
        return None
    return value if isinstance(value, dict) and value else None


def parse_json_reply(text: str | None) -> tuple[dict[str, Any] | None, Literal["ok", "repaired", "failed"]]:
    """Extract the JSON object from a VLM reply.

    Args:
        text: the reply text (None or empty gives "failed").

    Returns:
        (object, status): status "ok" when a strictly valid JSON object was found (bare, fenced
        or surrounded by prose), "repaired" when `json_repair` was needed, else (None, "failed").
    """
    if not text or not text.strip():
        return None, "failed"
    body = _THINK.sub("", text).strip()
    fences = _FENCE.findall(body)
    whole = fences[0].strip() if len(fences) == 1 and body.startswith("```") else body
    value = _strict(whole)
    if value is not None:
        return value, "ok"
    for block in reversed(fences):
        value = _strict(block.strip()) or _last_embedded_object(block)
        if value is not None:
            return value, "ok"
    value = _last_embedded_object(body)
    if value is not None:
        return value, "ok"
    start = body.find("{")
    if start != -1:
        value = _repair(fences[-1] if fences else body[start:])
        if value is not None:
            return value, "repaired"
    return None, "failed"


def normalise_label(value: Any) -> str:
    """Lower-case, strip quotes/punctuation at the ends, and collapse inner whitespace."""
    return " ".join(str(value).strip().strip("\"'`.,;:!").split()).lower()


def validate_choice(value: Any, options: Iterable[str]) -> str | None:
    """Return the option `value` names (case- and whitespace-insensitive), else None.

    Args:
        value: what the VLM chose (any JSON value; non-strings never match).
        options: the valid choices in their canonical spelling.
    """
    if not isinstance(value, str):
        return None
    key = normalise_label(value)
    for option in options:
        if normalise_label(option) == key:
            return option
    return None
