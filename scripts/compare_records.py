"""Field-by-field agreement of two run folders' records, episode by episode (same task, arm and seed).

Used for docs/claims.md's cross-CPU measurement: the committed (Intel, native AVX-512) folder against the same
command rerun under the pinned numerics on another machine.

    python scripts/compare_records.py docs/results/steering_PickCube-v1_qpos0.1 outputs/cap_avx2 --arms base
"""

from __future__ import annotations

import argparse
from pathlib import Path

from eve_gym.runs import read_records

FIELDS = ("success_once", "failure_label", "events", "length", "triggers", "verifier_calls", "return", "stac_max")


def _records(folder: Path, arms: set[str] | None) -> dict[tuple, dict]:
    recs = read_records(folder)  # episodes.jsonl or the committed episodes.jsonl.gz
    return {(r["task"], r["arm"], r["seed"]): r for r in recs if arms is None or r["arm"] in arms}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    p.add_argument("--arms", nargs="*", help="only these arms (default: every arm both folders hold)")
    args = p.parse_args(argv)
    arms = set(args.arms) if args.arms else None
    a, b = _records(args.a, arms), _records(args.b, arms)
    keys = sorted(set(a) & set(b))
    print(f"{len(keys)} episodes in both ({len(a)} in {args.a}, {len(b)} in {args.b})")
    for f in FIELDS:
        print(f"  {f:<15} equal in {sum(a[k].get(f) == b[k].get(f) for k in keys)}/{len(keys)}")
    sa, sb = sum(bool(a[k]["success_once"]) for k in keys), sum(bool(b[k]["success_once"]) for k in keys)
    print(f"  successes: {sa} in {args.a.name}, {sb} in {args.b.name}")


if __name__ == "__main__":
    main()
