"""Records (issue 37): the ``ensemble`` arm's Primitive answers on the pixel rows against the Panda state rows.

Reads the committed run folders (``eve_gym.runs.read_records``) and prints, per folder: the ensemble's
rescued / lost episodes against the folder's base arm (same seeds), the Primitive's answers (counted over
``extra.interventions``), how often two consecutive Left / Right nudges of one episode keep or flip their sign,
the crossing of "the answer at replan 2 is Gripper Open" with the episode's outcome, the median reference-to-nominal
distance at the first ask (``z_nominal``, env action units) and the base arm's median episode length when it
succeeds (how fast the policy is).

    PYTHONPATH=$PWD nice -n 15 python research/pixel_primitive_records.py
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from eve_gym.runs import read_records

FOLDERS = [
    f"simpler_steering_PutCubeOnPlatePixels-v1_{v}"
    for v in ("nominal", "light0.5", "distract4", "bg1", "light0.5_diffusion", "distract4_diffusion")
]
FOLDERS += ["default_flow_PickCube-v1_qpos0.1", "default_StackCube-v1_qpos0.1"]


def summarise(folder: Path) -> dict:
    recs = read_records(folder)
    ens = [r for r in recs if r["arm"] == "ensemble"]
    base = {r["seed"]: r["success_once"] for r in recs if r["arm"] == "base"}
    labels, cross, keep, flip, rescued, lost = Counter(), Counter(), 0, 0, 0, 0
    keep_lost = flip_lost = 0
    z0 = []
    for r in ens:
        log = r["extra"]["interventions"]
        prims = [i["choice"].get("oracle-primitive") for i in log]
        labels.update(prims)
        nudges = [p for p in prims if p in ("Nudge Left", "Nudge Right")]
        keep += sum(x == y for x, y in zip(nudges, nudges[1:]))
        flip += sum(x != y for x, y in zip(nudges, nudges[1:]))
        at = {i["replan"]: i for i in log}
        opened = (at.get(2, {}).get("choice") or {}).get("oracle-primitive") == "Gripper Open"
        cross[(opened, r["success_once"])] += 1
        z0 += [i["z_nominal"] for i in log if i["replan"] == 0 and i["z_nominal"] is not None]
        b = base.get(r["seed"])
        rescued += bool(b is False and r["success_once"])
        lost += bool(b and not r["success_once"])
        if b and not r["success_once"]:
            keep_lost += sum(x == y for x, y in zip(nudges, nudges[1:]))
            flip_lost += sum(x != y for x, y in zip(nudges, nudges[1:]))
    lengths = [r["length"] for r in recs if r["arm"] == "base" and r["success_once"]]
    return {
        "n": len(ens),
        "rescued": rescued,
        "lost": lost,
        "base_successes": sum(map(bool, base.values())),
        "labels": dict(labels.most_common()),
        "keep": keep,
        "flip": flip,
        "keep_lost": keep_lost,
        "flip_lost": flip_lost,
        "cross": cross,
        "z0": float(np.median(z0)) if z0 else float("nan"),
        "base_len": float(np.median(lengths)),
    }


def main() -> None:
    for name in FOLDERS:
        s = summarise(Path("docs/results") / name)
        c = s["cross"]
        print(
            f"{name}: ensemble {s['n']} episodes, rescued/lost {s['rescued']}/{s['lost']} "
            f"(of {s['base_successes']} base successes)"
        )
        print(f"  primitive answers {s['labels']}")
        print(
            f"  consecutive Left/Right nudges: same sign {s['keep']}, flipped {s['flip']} "
            f"(in the lost episodes: {s['keep_lost']}, {s['flip_lost']})"
        )
        print(
            f"  Gripper Open at replan 2: {c[(True, False)]} failed, {c[(True, True)]} succeeded; "
            f"otherwise: {c[(False, False)]} failed, {c[(False, True)]} succeeded"
        )
        print(
            f"  z_nominal at the first ask (median) {s['z0']:.3f}; base successes' median length "
            f"{s['base_len']:.0f} steps"
        )


if __name__ == "__main__":
    main()
