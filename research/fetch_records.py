"""What the committed FetchPick-v1@qpos1.0 records say about the failing pre-grasp, per arm and failure label.

Reads a run folder's records (``eve_gym.runs.read_records``; default the committed
``docs/results/steering_FetchPick-v1_qpos1.0``: arms base, always, always_pivot_hold, ensemble and the
best-of-40 ``ceiling``, 100 paired episodes each, seeds 1000-1099) and prints:

* per arm, each failure label's count, its event lists, median length and median STAC maximum;
* the base -> ceiling transitions of the paired episodes (which labels the ceiling rescues, loses, moves);
* per arm and label, the oracle phases of the logged interventions and the phase of the last one;
* for the arms with the oracle Primitive, the share of its pre-grasp answers from replan 3 on that are
  ``Gripper Open`` (the oracle reads the fingers as closed while the cube is not held: a premature close).

    PYTHONPATH=. python research/fetch_records.py [--folder docs/results/steering_FetchPick-v1_qpos1.0]

With ``--verifier-calls <run>/verifier_calls/<task>__<arm>/verifier_calls.jsonl`` (a ``ceiling`` arm's log, which
keeps every candidate's cost in its reasoning) it prints instead, per oracle phase, how often the best of the K
costs beats their median by at least 1 cm: the replans where the samples disagree and selection can matter.
"""

from __future__ import annotations

import argparse
import json
import re
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from eve_gym.runs import read_records


def _primitive_answers(episode: dict, phase: str, from_replan: int) -> list[str]:
    out = []
    for iv in episode["extra"].get("interventions", []):
        choice = iv.get("choice", {})
        if iv["phase"] == phase and iv["replan"] >= from_replan and "oracle-primitive" in choice:
            out.append(str(choice["oracle-primitive"]))
    return out


def disagreement(path: str) -> None:
    """Per phase: replans, those where the best cost beats the median by >= 1 cm, and the seeds of those."""
    rows: dict[str, list[tuple[int, float]]] = defaultdict(list)
    with open(path) as f:
        for line in f:
            call = json.loads(line)
            phase = re.search(r"phase (\S+),", call["reasoning"] or "")
            costs = [float(c) for c in re.findall(r"candidate \d+=([\d.]+)", call["reasoning"] or "")]
            if phase and costs:
                rows[phase.group(1)].append((call["meta"]["seed"], float(np.median(costs) - min(costs))))
    for phase, gaps in rows.items():
        wide = [(seed, g) for seed, g in gaps if g >= 0.01]
        print(
            f"  {phase:16s} replans {len(gaps):3d}  best >= 1 cm under the median: {len(wide):3d}  "
            f"{[(seed, round(g, 3)) for seed, g in wide]}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--folder", default="docs/results/steering_FetchPick-v1_qpos1.0")
    ap.add_argument("--base", default="base")
    ap.add_argument("--ceiling", default="ceiling")
    ap.add_argument("--verifier-calls", default=None)
    args = ap.parse_args()
    if args.verifier_calls:
        disagreement(args.verifier_calls)
        return
    by: dict[str, dict[int, dict]] = defaultdict(dict)
    for e in read_records(Path(args.folder)):
        by[e["arm"]][e["seed"]] = e
    print("== labels per arm: count, events, median length, median stac_max")
    for arm, eps in sorted(by.items()):
        wins = sum(e["success_once"] for e in eps.values())
        print(f"{arm}: {wins}/{len(eps)}")
        for lab, n in Counter(e["failure_label"] for e in eps.values()).most_common():
            sel = [e for e in eps.values() if e["failure_label"] == lab]
            ev = Counter(tuple(e["events"]) for e in sel).most_common(2)
            print(
                f"  {lab:24s} {n:3d}  events {ev}  length {np.median([e['length'] for e in sel]):.0f}  "
                f"stac_max {np.median([e['stac_max'] for e in sel]):.3f}"
            )
    if args.base in by and args.ceiling in by:
        b, c = by[args.base], by[args.ceiling]
        print(f"== {args.base} -> {args.ceiling} label transitions (paired seeds)")
        for (lb, lc), n in sorted(Counter((b[s]["failure_label"], c[s]["failure_label"]) for s in b if s in c).items()):
            print(f"  {lb:24s} -> {lc:24s} {n:3d}")
        res = [s for s in b if s in c and not b[s]["success_once"] and c[s]["success_once"]]
        lost = [s for s in b if s in c and b[s]["success_once"] and not c[s]["success_once"]]
        print(f"  rescued {sorted(res)}; lost {sorted(lost)}")
    print("== intervention phases per arm and label (all replans; phase of the last)")
    for arm, eps in sorted(by.items()):
        for lab in sorted({e["failure_label"] for e in eps.values()}):
            sel = [e for e in eps.values() if e["failure_label"] == lab]
            ivs = [e["extra"].get("interventions", []) for e in sel]
            if not any(ivs):
                continue
            phases = Counter(i["phase"] for iv in ivs for i in iv)
            last = Counter(iv[-1]["phase"] for iv in ivs if iv)
            print(f"  {arm:18s} {lab:24s} {dict(phases)}  last {dict(last)}")
    print("== oracle Primitive in pre-grasp from replan 3: share of answers 'Gripper Open' per episode")
    for arm, eps in sorted(by.items()):
        for lab in sorted({e["failure_label"] for e in eps.values()}):
            shares = []
            for e in eps.values():
                ans = _primitive_answers(e, "pre-grasp", 3) if e["failure_label"] == lab else []
                if ans:
                    shares.append(sum(a.startswith("Gripper Open") for a in ans) / len(ans))
            if shares:
                print(
                    f"  {arm:18s} {lab:24s} episodes {len(shares):3d}  median share {np.median(shares):.2f}  "
                    f"episodes with share >= 0.5: {sum(s >= 0.5 for s in shares)}"
                )


if __name__ == "__main__":
    main()
