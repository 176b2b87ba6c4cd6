"""Model cards of checkpoints: the weights' SHA-256 they record, what a card tells the stack (the guidance scale
a policy is steered at), and the table of shipped checkpoints.

A card (``card.json``, written by ``eve-train``) records ``weights_sha256``: ``{file name: hex digest}``
of the weights it describes (an SB3 agent, saved without a card, records it in its ``config.json``,
which holds its algorithm, spaces and training: :func:`card_path`).
:func:`eve_gym.policies.factory.load_policy` calls :func:`verify_weights`,
which refuses a checkpoint whose weights changed after its card was written (one line naming the
file), unless ``accept_modified=True`` (``eve-eval --accept-modified-weights``, for local experiments;
logged). A card without the field (written before it existed) loads with a logged warning; a folder
without a card is not checked. ``python -m eve_gym.policies.cards`` prints the table of shipped
checkpoints; ``python -m eve_gym.policies.cards --sha256 FOLDER...`` writes the digests into cards.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import sys
from pathlib import Path

from eve_gym.policies.configuration import DEFAULT_GUIDANCE_SCALE, GUIDANCE_SCALE_BY_FAMILY

__all__ = ["CHECKPOINT_DIR", "WEIGHT_FILES", "available_checkpoints", "card_path", "checkpoint_table",
           "guidance_scale_of", "record_weights_sha256", "verify_weights", "weights_sha256"]

logger = logging.getLogger(__name__)

#: the checkpoints shipped with the package (one folder each; :func:`eve_gym.policies.factory.load_policy`
#: loads them by name).
CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "checkpoints"


def available_checkpoints() -> list[str]:
    """Names of the checkpoints shipped with the package."""
    return sorted(p.name for p in CHECKPOINT_DIR.glob("*") if (p / "config.json").is_file())


WEIGHT_FILES = ("model.safetensors",)
"""The files of a checkpoint folder whose digests a card records."""


def weights_sha256(folder: str | Path) -> dict[str, str]:
    """``{file name: SHA-256 hex}`` of the weight files present in ``folder``.

    Example:
        >>> sorted(weights_sha256(CHECKPOINT_DIR / "PickCube-v1-diffusion"))
        ['model.safetensors']
    """
    out = {}
    for name in WEIGHT_FILES:
        path = Path(folder) / name
        if path.is_file():
            h = hashlib.sha256()
            with path.open("rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            out[name] = h.hexdigest()
    return out


def card_path(folder: str | Path) -> Path | None:
    """The file that records ``folder``'s ``weights_sha256``: its ``card.json``, or, for an SB3 agent saved
    without one (``eve_gym.policies.sb3``), its ``config.json``; None for a folder with neither.

    Example:
        >>> card_path(CHECKPOINT_DIR / "Pendulum-v1-sac").name, card_path(CHECKPOINT_DIR / "PickCube-v1-flow").name
        ('config.json', 'card.json')
    """
    folder = Path(folder)
    if (folder / "card.json").is_file():
        return folder / "card.json"
    config = folder / "config.json"
    if config.is_file():
        try:
            if json.loads(config.read_text()).get("type") == "sb3":
                return config
        except (ValueError, AttributeError):
            return None
    return None


def verify_weights(folder: str | Path, *, accept_modified: bool = False) -> None:
    """Checks the weights in ``folder`` against the ``weights_sha256`` of its card (:func:`card_path`).

    Raises:
        eve_gym.policies.modeling.CheckpointError: a digest differs (one line naming the file), unless
            ``accept_modified`` (then a warning is logged), or the card does not parse.
    """
    from eve_gym.policies.modeling import CheckpointError  # noqa: PLC0415  keeps torch off eve-report --help

    folder = Path(folder)
    card = card_path(folder)
    if card is None:
        return
    try:
        want = json.loads(card.read_text()).get("weights_sha256")
    except (ValueError, AttributeError) as e:
        raise CheckpointError(f"{card} does not parse: {e}") from None
    if want is None:
        logger.warning("%s records no weights_sha256 (an older card): the weights are not verified; add it with "
                       "`python -m eve_gym.policies.cards --sha256 %s`", card, folder)
        return
    got = weights_sha256(folder)
    for name, digest in sorted(dict(want).items()):
        if got.get(name) == digest:
            continue
        msg = (f"{folder / name} does not match its {card.name}: SHA-256 {got.get(name, 'missing')[:16]}..., the card "
               f"records {str(digest)[:16]}... (the weights changed after the card was written); restore them, or "
               "pass --accept-modified-weights (load_policy(..., accept_modified_weights=True)) for a local experiment")
        if not accept_modified:
            raise CheckpointError(msg)
        logger.warning("accepted modified weights: %s", msg)


def record_weights_sha256(folder: str | Path) -> dict[str, str]:
    """Writes the digests of ``folder``'s weights into its card (:func:`card_path`; ``json.dumps(indent=2)``,
    its final newline kept)."""
    path = card_path(folder)
    if path is None:
        raise FileNotFoundError(f"{folder} has no card.json (nor an SB3 config.json) to record weights_sha256 in")
    text = path.read_text()
    card = json.loads(text)
    card["weights_sha256"] = weights_sha256(folder)
    path.write_text(json.dumps(card, indent=2) + ("\n" if text.endswith("\n") else ""))
    return card["weights_sha256"]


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
    if sys.argv[1:2] == ["--sha256"]:
        for f in sys.argv[2:]:
            print(f, record_weights_sha256(f))
    else:
        print(checkpoint_table())
