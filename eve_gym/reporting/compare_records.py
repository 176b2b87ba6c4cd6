"""Field-by-field agreement of two run folders' records, episode by episode (same task, arm and seed).

Used for docs/claims.md's cross-CPU measurement: the committed (Intel, native AVX-512) folder against the same
command rerun under the pinned numerics on another machine.

    eve-report compare docs/results/steering_PickCube-v1_qpos0.1 outputs/cap_avx2 --arms base
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from eve_gym.runs import read_records

__all__ = ["FIELDS", "compare"]

FIELDS = ("success_once", "failure_label", "events", "length", "triggers", "verifier_calls", "return", "stac_max")


def _records(folder: Path, arms: set[str] | None) -> dict[tuple, dict]:
    recs = read_records(folder)  # episodes.jsonl or the committed episodes.jsonl.gz
    return {(r["task"], r["arm"], r["seed"]): r for r in recs if arms is None or r["arm"] in arms}


def compare(a_folder: Path, b_folder: Path, arms: Iterable[str] | None = None) -> str:
    """The agreement of ``a_folder``'s and ``b_folder``'s records per field of :data:`FIELDS`, over the
    episodes both hold (same task, arm and seed; ``arms``: only these, default every arm), as text."""
    a_folder, b_folder = Path(a_folder), Path(b_folder)
    keep = set(arms) if arms else None
    a, b = _records(a_folder, keep), _records(b_folder, keep)
    keys = sorted(set(a) & set(b))
    lines = [f"{len(keys)} episodes in both ({len(a)} in {a_folder}, {len(b)} in {b_folder})"]
    for f in FIELDS:
        lines.append(f"  {f:<15} equal in {sum(a[k].get(f) == b[k].get(f) for k in keys)}/{len(keys)}")
    sa, sb = sum(bool(a[k]["success_once"]) for k in keys), sum(bool(b[k]["success_once"]) for k in keys)
    lines.append(f"  successes: {sa} in {a_folder.name}, {sb} in {b_folder.name}")
    return "\n".join(lines)
