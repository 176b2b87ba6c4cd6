"""The figures a prose template reads from a run folder's records beyond one summary row (:mod:`headline`).

Each is a small pure function of the records (or of :func:`eve_gym.reporting.diagnose_phases.diagnose`'s result
on them) and the template's ``key=value`` options; :func:`eve_gym.reporting.headline.render_template` calls them.

* ``ends``: how many of an arm's ``outcome`` (``lost`` or ``failed``) episodes have their last intervention in
  ``phase`` (``eve-report diagnose-phases``' "last phase of ... episodes"); without ``phase``, all of them.
* ``first``: how many of an arm's ``outcome`` episodes (``rescued``, ``lost``, ``kept``, ``failed``) first changed
  their chunk in ``phase`` (its first table).
* ``z``: the mean ``|z - nominal|`` of an arm's interventions in ``phase`` (its second table), ``digits`` decimals.
* ``abstain``: the share of ``verifier``'s calls in ``phase`` on which it abstained, in per cent.
* ``answers``: how many of an arm's interventions (in ``phase``, of ``outcome`` episodes, when named) have
  ``verifier`` answering ``choice`` (underscores read as spaces: ``choice=Nudge_Right``; ``choice=*``: every call of
  the verifier, abstentions included); ``outcome=not-lost``: the episodes not lost.
* ``guided``: the share of an arm's replans that were guided (asked or held): its interventions over its replans,
  ceil(length / ``rows``) per episode, ``rows`` the chunk rows executed per replan (8 for the shipped policies).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from eve_gym.reporting.diagnose_phases import diagnose

#: the template fields this module computes
FIELDS = ("ends", "first", "z", "abstain", "answers", "guided")


class FigureError(ValueError):
    """A figure's options are missing or name nothing in the records."""


def select(records: Iterable[dict], seeds: str | None = None, episodes: str | None = None) -> list[dict]:
    """The records whose seed (``A-B``, inclusive) and episode id (``A-B``) lie in the ranges given."""

    def within(value: int, rng: str | None) -> bool:
        if rng is None:
            return True
        lo, _, hi = rng.partition("-")
        return int(lo) <= value <= int(hi or lo)

    return [r for r in records if within(int(r["seed"]), seeds) and within(int(r["episode_id"]), episodes)]


def _diag(records: list[dict], task: str, arm: str, base: str) -> dict:
    got = diagnose([r for r in records if r["task"] == task and r["arm"] in (arm, base)], base)
    d = got.get((task, arm))
    if d is None:
        raise FigureError(f"{task} {arm}: no episodes paired with {base!r}")
    return d


def _need(options: dict, *keys: str) -> list[str]:
    missing = [k for k in keys if k not in options]
    if missing:
        raise FigureError(f"want {' '.join(k + '=...' for k in missing)}")
    return [options[k] for k in keys]


def ends(d: dict, outcome: str, phase: str | None) -> int:
    c = d["ends"].get(outcome, {})
    return sum(c.values()) if phase is None else c.get(phase, 0)


def first(d: dict, outcome: str, phase: str) -> int:
    return d["outcomes"].get(phase, {}).get(outcome, 0)


def mean_z(d: dict, phase: str) -> float:
    c = d["phases"].get(phase)
    if not c or not c["with_z"]:
        raise FigureError(f"no intervention with |z - nominal| in phase {phase!r}")
    return d["z_sum"][phase] / c["with_z"]


def abstain_share(d: dict, phase: str, verifier: str) -> float:
    c = d["phases"].get(phase)
    if not c or not c["interventions"]:
        raise FigureError(f"no intervention in phase {phase!r}")
    return c[f"abstain:{verifier}"] / c["interventions"]


def answers(
    records: Iterable[dict],
    task: str,
    arm: str,
    verifier: str,
    choice: str,
    *,
    phase: str | None = None,
    outcome: str | None = None,
    base: str = "base",
) -> int:
    """Interventions of ``arm`` on ``task`` where ``verifier`` answered ``choice`` (of ``outcome`` episodes:
    ``lost``/``rescued``/... against the base twin, ``not-lost`` etc. their complement, or ``success``/``failure``)."""
    records = list(records)
    twin = {r["episode_id"]: bool(r["success_once"]) for r in records if r["task"] == task and r["arm"] == base}
    n = 0
    for r in records:
        if r["task"] != task or r["arm"] != arm or r.get("error"):
            continue
        mine = bool(r["success_once"])
        if outcome in ("success", "failure") and mine != (outcome == "success"):
            continue
        if outcome is not None and outcome.removeprefix("not-") in ("rescued", "lost", "kept", "failed"):
            b = twin.get(r["episode_id"])
            got = (
                None
                if b is None
                else ("rescued" if mine and not b else "lost" if b and not mine else "kept" if mine else "failed")
            )
            if b is None or (got == outcome.removeprefix("not-")) == outcome.startswith("not-"):
                continue
        for e in (r.get("extra") or {}).get("interventions") or []:
            asked = e.get("choice") or {}
            if (phase is None or e.get("phase") == phase) and verifier in asked and choice in ("*", asked[verifier]):
                n += 1
    return n


def replans(record: dict, rows: int) -> int:
    """The replans an episode of ``record["length"]`` env steps has, ``rows`` executed per replan.

    >>> replans({"length": 20}, 8)
    3
    """
    return math.ceil(int(record["length"]) / rows)


def guided_share(records: Iterable[dict], task: str, arm: str, rows: int) -> float:
    """Interventions per replan of ``arm`` on ``task`` (crashed episodes left out), ``rows`` rows per replan.

    >>> recs = [{"task": "T", "arm": "a", "length": 16, "interventions": 2, "error": None},
    ...         {"task": "T", "arm": "a", "length": 20, "interventions": 1, "error": None}]
    >>> guided_share(recs, "T", "a", 8)  # 3 interventions over 2 + 3 replans
    0.6
    """
    mine = [r for r in records if r["task"] == task and r["arm"] == arm and not r.get("error")]
    if not mine:
        raise FigureError(f"no {arm!r} episodes on {task}")
    if rows < 1:
        raise FigureError(f"rows must be >= 1, got {rows}")
    return sum(r["interventions"] for r in mine) / sum(replans(r, rows) for r in mine)


def figure(name: str, records: list[dict], task: str, arm: str, options: dict, base: str = "base") -> str:
    """The text of figure ``name`` (one of :data:`FIELDS`) of ``arm`` on ``task``."""
    if name == "guided":
        (rows,) = _need(options, "rows")
        return f"{guided_share(records, task, arm, int(rows)):.{int(options.get('digits', 2))}f}"
    if name == "answers":
        verifier, choice = _need(options, "verifier", "choice")
        return str(
            answers(
                records,
                task,
                arm,
                verifier,
                choice.replace("_", " "),
                phase=options.get("phase"),
                outcome=options.get("outcome"),
                base=base,
            )
        )
    d = _diag(records, task, arm, base)
    if name == "ends":
        (outcome,) = _need(options, "outcome")
        return str(ends(d, outcome, options.get("phase")))
    if name == "first":
        outcome, phase = _need(options, "outcome", "phase")
        return str(first(d, outcome, phase))
    if name == "z":
        (phase,) = _need(options, "phase")
        return f"{mean_z(d, phase):.{int(options.get('digits', 2))}f}"
    if name == "abstain":
        phase, verifier = _need(options, "phase", "verifier")
        return f"{100 * abstain_share(d, phase, verifier):.0f}"
    raise FigureError(f"unknown figure {name!r}")
