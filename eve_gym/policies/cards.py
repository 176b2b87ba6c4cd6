"""Prints the table of shipped checkpoints from their model cards (``python -m eve_gym.policies.cards``)."""
from __future__ import annotations

import json

from eve_gym.policies.factory import CHECKPOINT_DIR, available_checkpoints

__all__ = ["checkpoint_table"]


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
