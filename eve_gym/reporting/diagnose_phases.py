"""Rescued / lost by oracle phase, from a run folder's episodes.jsonl (each arm paired with the base arm).

Reads the per-intervention log that ``VerifierEnsemble`` writes into each steered episode record's
``extra["interventions"]`` (replan, phase, each verifier's choice, whether there was a reference,
``z_nominal`` = RMS distance between the reference z and the nominal chunk). Records without it
(older runs) are counted as "no log" and skipped.

Because every arm draws the same candidates as the base arm until its executed chunk first differs
(common random numbers), the phase of the *first intervention that changed the chunk*
(``z_nominal > --eps``) is where a steered episode leaves its base twin: the table counts, per such
phase, the episodes rescued (steered succeeded, base failed), lost (the reverse), kept and
still failed. A second table gives, per phase, the interventions, each verifier's abstentions,
the fallbacks (no reference), the share that changed the chunk and the mean ``z_nominal``; a third
the phase of the last intervention of lost and of still-failed episodes (where they end).

    eve-report diagnose-phases outputs/eval/RUN [--base base] [--base-from RUN0] [--json out.json]
"""
from __future__ import annotations

import json
import sys
from collections import Counter, defaultdict
from pathlib import Path

from eve_gym.runs import RunDirectory

PHASE_ORDER = ["pre-grasp", "descend", "close", "carry", "release", "reposition", "push", None]


def _order(phase) -> tuple[int, str]:
    return (PHASE_ORDER.index(phase) if phase in PHASE_ORDER else len(PHASE_ORDER) - 1, str(phase))


def diagnose(records: list[dict], base: str = "base", eps: float = 1e-6) -> dict:
    """{(task, arm): {"outcomes": ..., "phases": ..., "ends": ...}} for every arm paired with ``base``."""
    ok = {(r["task"], r["arm"], r["episode_id"]): bool(r["success_once"]) for r in records if not r.get("error")}
    out: dict = {}
    for r in records:
        if r["arm"] == base or r.get("error"):
            continue
        key = (r["task"], r["arm"])
        d = out.setdefault(key, {"episodes": 0, "no_log": 0, "unpaired": 0,
                                 "outcomes": defaultdict(Counter), "phases": defaultdict(Counter),
                                 "z_sum": defaultdict(float), "ends": defaultdict(Counter)})
        d["episodes"] += 1
        log = (r.get("extra") or {}).get("interventions")
        if log is None:
            d["no_log"] += 1
            continue
        twin = ok.get((r["task"], base, r["episode_id"]))
        if twin is None:
            d["unpaired"] += 1
            continue
        mine = bool(r["success_once"])
        outcome = ("rescued" if mine and not twin else "lost" if twin and not mine
                   else "kept" if mine else "failed")
        first = next((e for e in log if e.get("z_nominal") is not None and e["z_nominal"] > eps), None)
        d["outcomes"][first["phase"] if first else "no change"][outcome] += 1
        for e in log:
            c = d["phases"][e["phase"]]
            c["interventions"] += 1
            c["fallback"] += not e["reference"]
            for name, choice in e["choice"].items():
                c[f"abstain:{name}"] += choice is None
            if e.get("z_nominal") is not None:
                c["with_z"] += 1
                c["changed"] += e["z_nominal"] > eps
                d["z_sum"][e["phase"]] += e["z_nominal"]
        if outcome in ("lost", "failed") and log:
            d["ends"][outcome][log[-1]["phase"]] += 1
    return out


def report(result: dict) -> str:
    lines = []
    for (task, arm), d in sorted(result.items()):
        lines.append(f"\n{task} | {arm} vs base: {d['episodes']} episodes"
                     + (f", {d['no_log']} without an intervention log" if d["no_log"] else "")
                     + (f", {d['unpaired']} without a base twin" if d["unpaired"] else ""))
        lines.append(f"  {'first change in phase':22s} {'rescued':>8s} {'lost':>6s} {'kept':>6s} {'failed':>7s}")
        tot = Counter()
        for phase, c in sorted(d["outcomes"].items(), key=lambda kv: _order(kv[0])):
            tot.update(c)
            lines.append(f"  {str(phase):22s} {c['rescued']:8d} {c['lost']:6d} {c['kept']:6d} {c['failed']:7d}")
        lines.append(f"  {'all':22s} {tot['rescued']:8d} {tot['lost']:6d} {tot['kept']:6d} {tot['failed']:7d}")
        names = sorted({k.split(':', 1)[1] for c in d["phases"].values() for k in c if k.startswith("abstain:")})
        head = f"  {'phase':12s} {'interv':>7s} {'fallback':>9s} {'changed':>8s} {'|z-nom|':>8s} " + \
            " ".join(f"{'abst ' + n:>20s}" for n in names)
        lines.append(head)
        for phase, c in sorted(d["phases"].items(), key=lambda kv: _order(kv[0])):
            n = c["interventions"]
            z = d["z_sum"][phase] / c["with_z"] if c["with_z"] else float("nan")
            changed = c["changed"] / c["with_z"] if c["with_z"] else float("nan")
            lines.append(f"  {str(phase):12s} {n:7d} {c['fallback'] / n:9.2f} {changed:8.2f} {z:8.4f} "
                         + " ".join(f"{c['abstain:' + k] / n:20.2f}" for k in names))
        for outcome in ("lost", "failed"):
            if d["ends"][outcome]:
                items = sorted(d["ends"][outcome].items(), key=lambda kv: _order(kv[0]))
                ends = ", ".join(f"{p}: {n}" for p, n in items)
                lines.append(f"  last phase of {outcome} episodes: {ends}")
    return "\n".join(lines)


def run(runs: list[str], *, base: str = "base", base_from: str | None = None, eps: float = 1e-6,
        json_out: str | None = None) -> int:
    """``eve-report diagnose-phases``: prints the tables of ``runs`` (read together); 1 when they hold no record."""
    records = [r for run in runs for r in RunDirectory(run).read_records() if base_from is None or r["arm"] != base]
    if base_from is not None:
        records += [r for r in RunDirectory(base_from).read_records() if r["arm"] == base]
    if not records:
        print(f"no records in {runs}", file=sys.stderr)
        return 1
    result = diagnose(records, base, eps)
    print(f"runs: {', '.join(runs)} ({len(records)} records)" + report(result))
    if json_out:
        Path(json_out).write_text(json.dumps({f"{t}|{a}": {k: (dict(v) if isinstance(v, dict) else v)
                                                           for k, v in d.items()}
                                              for (t, a), d in result.items()}, indent=1, default=dict))
    return 0
