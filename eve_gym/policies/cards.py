"""Model cards: the table of shipped checkpoints (``python -m eve_gym.policies.cards``) and what a card tells the
stack (the guidance scale a policy is steered at)."""
from __future__ import annotations

import json
import math

from eve_gym.policies.configuration import DEFAULT_GUIDANCE_SCALE, GUIDANCE_SCALE_BY_FAMILY
from eve_gym.policies.factory import CHECKPOINT_DIR, available_checkpoints

__all__ = ["checkpoint_table", "guidance_scale_of"]


def guidance_scale_of(policy) -> tuple[float, str]:
    """The guidance scale ``policy`` is steered at when the user names none, and where it came from.

    In order: the card's ``"guidance_scale"`` (``policy.card``: a shipped or trained checkpoint's card.json, or
    the card a policy server sends in its metadata, ``eve_gym.policies.remote``); the default of the policy's
    family (:data:`~eve_gym.policies.configuration.GUIDANCE_SCALE_BY_FAMILY`, by the config's or the card's
    ``policy_type``); :data:`~eve_gym.policies.configuration.DEFAULT_GUIDANCE_SCALE`.

    Raises:
        ValueError: the card's value is not a finite number >= 0 (a broken card, named).

    Example:
        >>> class Flow:
        ...     card = {"policy_type": "flow_matching"}
        >>> guidance_scale_of(Flow())
        (7.5, 'policy family flow_matching')
        >>> Flow.card = {"policy_type": "flow_matching", "guidance_scale": 5}
        >>> guidance_scale_of(Flow())
        (5.0, 'card')
        >>> guidance_scale_of(object())
        (2.0, 'default (no card, no policy family)')
    """
    card = getattr(policy, "card", None) or {}
    if "guidance_scale" in card:
        value = card["guidance_scale"]
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value >= 0
        if not ok:
            where = getattr(policy, "checkpoint_dir", None) or getattr(policy, "url", None) or type(policy).__name__
            raise ValueError(f"{where}: card.json `guidance_scale` must be a finite number >= 0, got {value!r}")
        return float(value), "card"
    family = getattr(getattr(policy, "config", None), "policy_type", None) or card.get("policy_type")
    if family in GUIDANCE_SCALE_BY_FAMILY:
        return GUIDANCE_SCALE_BY_FAMILY[family], f"policy family {family}"
    return DEFAULT_GUIDANCE_SCALE, "default (no card, no policy family)"


def checkpoint_table() -> str:
    """A markdown table: name, task, controller, type, success ± Wilson 95% on the card's episodes."""
    rows = ["| checkpoint | task | controller | policy | params | success (Wilson 95%) | episodes, seeds | "
            "iterations | train wall | retrain |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name in available_checkpoints():
        card_path = CHECKPOINT_DIR / name / "card.json"
        if not card_path.is_file():
            continue
        c = json.loads(card_path.read_text())
        e = c["eval"]
        lo, hi = e["wilson95"]
        rows.append(
            f"| `{name}` | {c['env_id']} | {c['control_mode']} | {c['policy_type']} | {c['num_params'] / 1e6:.2f} M | "
            f"{e['successes']}/{e['episodes']} = {e['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] | "
            f"{e['episodes']}, {e['seed']}..{e['seed'] + e['episodes'] - 1}, {e['max_episode_steps']} steps | "
            f"{c['iterations']} (best {c['best_iteration']}) | {c['wall_time_s'] / 60:.0f} min | `{c['command']}` |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(checkpoint_table())
