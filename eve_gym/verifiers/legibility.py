"""Per-arm legibility of a run's prompt images, from its verifier audit logs (for ``summary.json``).

Every Pivot and Primitive call records what its image carried (``legibility`` in
``verifier_calls.jsonl``, :func:`eve_gym.ops.legibility.legibility`); this module aggregates those
records per task, arm and verifier with :func:`eve_gym.ops.legibility.summarize_legibility`.
Oracle calls draw no image and carry none.

Example:
    >>> import json, tempfile, pathlib
    >>> with tempfile.TemporaryDirectory() as d:
    ...     calls = pathlib.Path(d, "verifier_calls", "PickCube-v1_qpos0.1__always")
    ...     calls.mkdir(parents=True)
    ...     rows = [{"verifier": "pivot", "legibility": {"min_end_separation_px": s, "separation_ok": s >= 20}}
    ...             for s in (10.0, 30.0, 40.0)]
    ...     _ = calls.joinpath("verifier_calls.jsonl").write_text("\\n".join(json.dumps(r) for r in rows))
    ...     out = legibility_by_arm(d, tasks=["PickCube-v1@qpos0.1"])
    >>> out["PickCube-v1@qpos0.1"]["always"]["pivot"]["frac_separation_ok"]
    0.6667
"""

from __future__ import annotations

import json
import logging
import os
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from eve_gym.ops.legibility import summarize_legibility

__all__ = ["legibility_by_arm"]

logger = logging.getLogger(__name__)


def legibility_by_arm(out_dir: str | os.PathLike[str], tasks: Iterable[str] = ()) -> dict[str, Any]:
    """{task: {arm: {verifier: summary}}} over ``out_dir/verifier_calls/<task>__<arm>/`` logs.

    ``tasks`` maps the folder names (``@`` written as ``_``) back to task names; a folder that
    matches none keeps its own name. Unreadable lines are skipped and counted in the log.
    Arms with no legibility records (oracle-only) are left out.
    """
    root = Path(out_dir) / "verifier_calls"
    names = {t.replace("@", "_"): t for t in tasks}
    out: dict[str, Any] = {}
    if not root.is_dir():
        return out
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and "__" in p.name):
        calls = folder / "verifier_calls.jsonl"
        if not calls.is_file():
            continue
        task_key, _, arm = folder.name.rpartition("__")
        per_verifier: dict[str, list] = defaultdict(list)
        bad = 0
        with calls.open(encoding="utf-8") as f:
            for line in f:
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    bad += 1
                    continue
                if rec.get("legibility"):
                    per_verifier[str(rec.get("verifier"))].append(rec["legibility"])
        if bad:
            logger.warning("%s: %d unreadable audit lines skipped", calls, bad)
        if per_verifier:
            task = names.get(task_key, task_key)
            out.setdefault(task, {})[arm] = {v: summarize_legibility(rows) for v, rows in sorted(per_verifier.items())}
    return out
