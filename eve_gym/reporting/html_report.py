"""``report.html``: one page per evaluation folder that a person can browse, built from what is on disk.

:func:`write_html_report` reads a run directory (a finished run, a run still in progress, or the
output of ``eve-eval merge``) and writes, under it:

* ``report.html``: the page. Static parts: the run's provenance (``manifest.json``), the paired
  table (:func:`eve_gym.reporting.report.summarize`: k/n, Wilson interval, difference to the base arm,
  exact McNemar p, rescued/lost, cost per episode), the outcome-label counts, the Sankey of each
  steered arm (``sankey/*.png`` by relative link, its interactive ``.html`` linked, and the
  transition counts as a table, which exists even before the run has written its Sankeys) and,
  when two or more arms call verifiers, a cost-benefit figure (success with its Wilson interval
  against verifier calls per episode, inline SVG). Dynamic part: per task and arm a sortable,
  paginated episode table (seed, outcome, MS-HAB label, interventions, calls, abstentions,
  latency; rescued and lost episodes marked), whose rows open the episode: its record, its video
  (``videos/``), and, per replan, each verifier call: the image as sent, the prompt, the reply, the
  parse status and the chosen candidate. The episode rows are inlined once as JSON; the plain
  JavaScript and CSS of ``report_assets/`` are inlined too, so the page needs no network.
* ``report_files/calls/<n>.js``: the verifier calls of a few episodes (about 400 kB a file), loaded
  only when one of them is opened (a ``<script>`` tag, so it works from ``file://`` as well as over
  HTTP); images are ``<img loading="lazy">`` links into ``verifier_calls/``. A 1,000-episode run stays fast: the page
  holds a few hundred bytes per episode and renders 25 rows per table page.

Every link is relative, so the folder can be copied or served as it is. A merged folder links the
videos and verifier calls of the folders it was merged from (``manifest.json["merged_from"]``) by
relative path when they exist.

Which calls belong to which episode. The audit log (:class:`eve_gym.verifiers.audit.AuditLog`) of
an arm is one file per (task, arm); a call whose ``meta`` has ``episode_id`` is matched on it.
Otherwise the calls are matched by order, which is exact only when one process ran the arm's
episodes and the counts add up: each record (in ``episodes.jsonl`` order) takes its
``verifier_calls`` next calls. Where the run used several workers, or the counts disagree (a crashed
or interrupted episode left calls behind), the calls are listed per arm, unattributed, with the
reason on the page: a wrong attribution would look real.

Example:
    >>> import tempfile
    >>> from eve_gym.runs import RunDirectory, make_record
    >>> run = RunDirectory(tempfile.mkdtemp())
    >>> _ = run.write_manifest({"config": {"tasks": ["T"], "episodes": 2, "workers": 1}})
    >>> for arm, oks in (("base", (0, 1)), ("eve", (1, 1))):
    ...     for i, ok in enumerate(oks):
    ...         run.append(make_record(arm=arm, task="T", episode_id=i, seed=i, success_once=bool(ok)))
    >>> path = write_html_report(run.out_dir)
    >>> path.name, "rescued" in path.read_text()
    ('report.html', True)
"""

from __future__ import annotations

import html
import json
import logging
import math
import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

from eve_gym.reporting.outcomes import is_success, label_is_success, outcome_label
from eve_gym.reporting.report import _safe_name, summarize
from eve_gym.reporting.sankey import sankey_counts
from eve_gym.runs import EpisodeRecord, RunDirectory, record_key, shard_episodes

__all__ = ["ASSETS_DIR", "REPORT_NAME", "collect_episodes", "read_calls", "try_write_html_report",
           "write_html_report"]

logger = logging.getLogger(__name__)

REPORT_NAME = "report.html"
ASSETS_DIR = "report_files"
CALLS_DIR = "verifier_calls"
CALLS_FILE = "verifier_calls.jsonl"
CHUNK_BYTES = 400_000
"""About this many bytes of verifier calls per ``report_files/calls/<n>.js`` (one file per episode would
mean thousands of files for a big run)."""

# Fields of a verifier call shown on the page (the rest of an audit line is bookkeeping).
_CALL_FIELDS = ("index", "verifier", "choice", "choice_label", "abstained", "parse_status", "latency_s",
                "endpoint", "error", "reasoning", "raw_reply", "legibility")


def _arm_folder(task: str, arm: str) -> str:
    """The folder / file stem the runner uses for a (task, arm) (``eval/runner.py``, ``eval/evaluate.py``)."""
    return f"{task.replace('@', '_')}__{arm}"


def read_calls(path: Path) -> list[dict[str, Any]]:
    """The calls of one ``verifier_calls.jsonl``; a line that does not parse is skipped with a warning."""
    calls = []
    if not path.is_file():
        return calls
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            call = json.loads(line)
        except json.JSONDecodeError:
            logger.warning("%s: line %d is not JSON (a call being written?); skipped", path, n)
            continue
        if isinstance(call, dict):
            calls.append(call)
    return calls


def _workers(manifest: Mapping[str, Any] | None) -> int:
    """The most worker processes any invocation of the run used (1 when unknown)."""
    if not manifest:
        return 1
    configs = [manifest.get("config") or {}] + [r.get("config") or {} for r in manifest.get("resumed", [])]
    return max([int(c.get("workers", 1) or 1) for c in configs if isinstance(c, dict)] or [1])


def _attribute(calls: list[dict[str, Any]], records: list[EpisodeRecord], *, workers: int,
               in_progress: bool) -> tuple[dict[int, list[dict[str, Any]]], list[dict[str, Any]], str]:
    """Matches one arm's calls to its episodes: ``({episode_id: calls}, unattributed calls, note)``."""
    if calls and all(isinstance(c.get("meta"), dict) and "episode_id" in c["meta"] for c in calls):
        by_id: dict[int, list[dict[str, Any]]] = {}
        for c in calls:
            by_id.setdefault(int(c["meta"]["episode_id"]), []).append(c)
        return by_id, [], ""
    expected = sum(int(r["verifier_calls"]) for r in records)
    if workers > 1:
        return {}, calls, (f"the run used {workers} worker processes and the audit records carry no "
                           "episode_id, so these calls cannot be matched to episodes")
    if len(calls) < expected or (len(calls) > expected and not in_progress):
        return {}, calls, (f"{len(calls)} calls on disk, {expected} in the episode records (a crashed or "
                           "interrupted episode?), so they are not matched to episodes by order")
    by_id, pos = {}, 0
    for r in records:
        n = int(r["verifier_calls"])
        if n:
            by_id[int(r["episode_id"])] = calls[pos:pos + n]
        pos += n
    rest = calls[pos:]
    return by_id, rest, ("calls of the episode in progress" if rest else "")


def _roots(out_dir: Path, manifest: Mapping[str, Any] | None) -> list[Path]:
    """``out_dir``, then the existing folders it was merged from (their videos and calls stay there)."""
    roots = [out_dir]
    for src in (manifest or {}).get("merged_from") or []:
        path = Path(str(src.get("path", ""))) if isinstance(src, dict) and src.get("path") else None
        if path is not None and not path.is_absolute():  # newer merges record it relative to the merged folder
            path = out_dir / path
        if path is not None and path.is_dir() and path.resolve() != out_dir.resolve():
            roots.append(path)
    return roots


def _expected_episodes(manifest: Mapping[str, Any] | None) -> int | None:
    """Episodes the run will have when done (tasks x arms x this shard's episodes); None if unknown."""
    try:
        entries = [manifest["config"]] + [r["config"] for r in manifest.get("resumed", [])]  # type: ignore[index]
        total = set()
        for c in entries:
            eps = shard_episodes(int(c["episodes"]), int(c.get("shard_id", 0)), int(c.get("num_shards", 1)))
            arms = [a["name"] if isinstance(a, dict) else str(a) for a in c["arms"]]
            total |= {(t, a, i) for t in c["tasks"] for a in arms for i in eps}
        return len(total)
    except (KeyError, TypeError, ValueError):
        return None


def collect_episodes(out_dir: Path, records: list[EpisodeRecord], manifest: Mapping[str, Any] | None,
                     *, in_progress: bool) -> tuple[dict[tuple[str, str, int], dict[str, Any]], list[dict[str, Any]]]:
    """Videos and verifier calls per episode key, with links relative to ``out_dir``.

    Returns:
        ``({(arm, task, episode_id): {"video": rel | None, "calls": [call] | None}}, groups)``: each
        call's ``image`` is rewritten relative to ``out_dir``; ``groups`` are the arms whose calls
        could not be matched to episodes: ``{"task", "arm", "note", "calls"}``.
    """
    found: dict[tuple[str, str, int], dict[str, Any]] = {}
    loose: list[dict[str, Any]] = []
    keys = {record_key(r) for r in records}
    for root in _roots(out_dir, manifest):
        rel = Path(os.path.relpath(root, out_dir))
        run = RunDirectory.__new__(RunDirectory)  # NOTE: no mkdir: a source folder is only read
        run.out_dir = root
        root_records = records if root == out_dir else [r for r in run.read_records() if record_key(r) in keys]
        root_manifest = manifest if root == out_dir else run.read_manifest()
        groups: dict[tuple[str, str], list[EpisodeRecord]] = {}
        for r in root_records:
            groups.setdefault((r["task"], r["arm"]), []).append(r)
            video = root / "videos" / f"{_arm_folder(r['task'], r['arm'])}__ep{r['episode_id']}.mp4"
            if video.is_file():
                entry = found.setdefault(record_key(r), {"video": None, "calls": None})
                entry["video"] = (rel / video.relative_to(root)).as_posix()
        for (task, arm), recs in groups.items():
            folder = root / CALLS_DIR / _arm_folder(task, arm)
            calls = read_calls(folder / CALLS_FILE)
            if not calls:
                continue
            names = [c.get("image") for c in calls if c.get("image")]
            shared = {name for name in names if names.count(name) > 1} if len(set(names)) < len(names) else set()
            for c in calls:
                if c.get("image"):
                    # NOTE: two processes logging one arm number their calls alike, so one image file can be
                    # written twice: then it may show another call's image, and the page says so
                    c["image_shared"] = c["image"] in shared
                    c["image"] = (rel / folder.relative_to(root) / str(c["image"])).as_posix()
            if shared:
                logger.warning("%s: %d image files written by more than one call", folder, len(shared))
            # NOTE: calls beyond the records are the running episode's only in a run never resumed; a killed
            # episode's calls stay in the log, ahead of those of the episodes run after the resume
            tail_ok = in_progress and root == out_dir and not (root_manifest or {}).get("resumed")
            by_id, rest, note = _attribute(calls, recs, workers=_workers(root_manifest), in_progress=tail_ok)
            for eid, cs in by_id.items():
                found.setdefault((arm, task, eid), {"video": None, "calls": None})["calls"] = cs
            if rest:
                loose.append({"task": task, "arm": arm, "note": note, "calls": rest})
    return found, loose


# ---------------------------------------------------------------------- formatting
def _num(value: Any, spec: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return format(value, spec)


def _p(value: Any) -> str:
    if value is None or not math.isfinite(float(value)):
        return "—"
    return f"{value:.2g}" if value < 1e-3 else f"{value:.3f}"


def _e(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _table(header: Sequence[str], rows: Iterable[Sequence[str]], cls: str = "") -> str:
    """An HTML table; cells are already-escaped HTML."""
    head = "".join(f"<th>{h}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f'<div class="scroll"><table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>'


def _paired_table(summary: Mapping[str, Any]) -> str:
    level = f"{100 * float(summary.get('confidence', 0.95)):g}%"
    header = ["task", "arm", "k/n", "rate", f"Wilson {level}", "Δ vs base", "McNemar p", "rescued / lost",
              "pairs", "interv/ep", "calls/ep", "abstain/ep", "s/ep"]
    rows = []
    for task in summary["tasks"]:
        for arm, entry in summary["per_task"][task].items():
            s, p, c = entry["success"], entry["paired"], entry["cost"]
            diff = _num(p["diff"], "+.3f") if p else "—"
            if p and p.get("p_value") is not None and math.isfinite(p["p_value"]) and p["p_value"] < 0.05:
                diff = f"<b>{diff}</b>"
            rows.append([_e(task), f"<code>{_e(arm)}</code>", f"{s['k']}/{s['n']}", _num(s["rate"], ".3f"),
                         f"[{_num(s['ci_low'], '.3f')}, {_num(s['ci_high'], '.3f')}]", diff,
                         _p(p["p_value"]) if p else "—",
                         f'<span class="rescued">{p["rescued"]}</span> / <span class="lost">{p["lost"]}</span>'
                         if p else "—", str(p["n_pairs"]) if p else "—",
                         _num(c["interventions"], ".2f"), _num(c["verifier_calls"], ".2f"),
                         _num(c["abstentions"], ".2f"), _num(c["wall_s"], ".1f")])
    return _table(header, rows, "paired")


def _failure_table(summary: Mapping[str, Any], task: str) -> str:
    entries = summary["per_task"][task]
    arms = list(entries)
    labels = list(dict.fromkeys(lab for arm in arms for lab in entries[arm]["failure_modes"]))
    labels.sort(key=lambda lab: (not label_is_success(lab), lab))
    rows = [[f'<span class="{"ok" if label_is_success(lab) else "bad"}">{_e(lab)}</span>',
             *(str(entries[a]["failure_modes"].get(lab, 0)) for a in arms)] for lab in labels]
    return _table(["MS-HAB label", *(f"<code>{_e(a)}</code>" for a in arms)], rows, "labels")


def _sankeys(out_dir: Path, records: list[EpisodeRecord], summary: Mapping[str, Any], task: str,
             base_arm: str) -> str:
    arms = [a for a in summary["per_task"][task] if a != base_arm]
    if base_arm not in summary["per_task"][task] or not arms:
        return ""
    parts = []
    for arm in arms:
        stem = f"sankey/{_safe_name(task)}__{_safe_name(base_arm)}_to_{_safe_name(arm)}"
        counts = sankey_counts(records, task, base_arm, arm)
        png, page = out_dir / f"{stem}.png", out_dir / f"{stem}.html"
        links = f' · <a href="{_e(stem)}.html">interactive</a>' if page.is_file() else ""
        img = (f'<img loading="lazy" alt="Sankey {_e(base_arm)} to {_e(arm)}" src="{_e(stem)}.png">'
               if png.is_file() else '<p class="note">no Sankey image yet (written when the run ends, or by '
               "<code>eve-eval report</code> after <code>summary.json</code>)</p>")
        rows = [[_e(a), _e(b), str(n)] for (a, b), n in sorted(counts.items(), key=lambda kv: -kv[1])]
        parts.append(f'<figure class="sankey" data-arm="{_e(arm)}"><figcaption><code>{_e(base_arm)}</code> → '
                     f"<code>{_e(arm)}</code> ({sum(counts.values())} paired episodes){links}</figcaption>{img}"
                     f"<details><summary>transition counts</summary>"
                     f"{_table([_e(base_arm), _e(arm), 'episodes'], rows, 'counts')}</details></figure>")
    return f'<details class="sankeys" open><summary>Sankey per steered arm</summary>{"".join(parts)}</details>'


def _cost_benefit_svg(summary: Mapping[str, Any], task: str) -> str:
    """Success (Wilson interval as a bar) against verifier calls per episode, one point per arm."""
    entries = summary["per_task"][task]
    pts = [(arm, float(e["cost"]["verifier_calls"]), e["success"]) for arm, e in entries.items()
           if math.isfinite(float(e["cost"]["verifier_calls"])) and e["success"]["n"]]
    if sum(1 for _, x, _ in pts if x > 0) < 2:
        return ""
    w, h, left, right, top, bottom = 760, 400, 56, 150, 16, 44
    xmax = max(x for _, x, _ in pts) * 1.08 or 1.0
    sx = lambda x: left + (w - left - right) * x / xmax
    # NOTE: the y axis starts at the lowest interval rounded down to 0.1, so close arms stay apart
    ylo = max(0.0, math.floor(10 * min(float(s["ci_low"]) for _, _, s in pts)) / 10)
    sy = lambda y: top + (h - top - bottom) * (1.0 - y) / (1.0 - ylo)
    out = [f'<svg class="costbenefit" viewBox="0 0 {w} {h}" width="{w}" height="{h}" role="img" '
           f'aria-label="success against verifier calls per episode, {_e(task)}">']
    for frac in (ylo + (1.0 - ylo) * i / 4 for i in range(5)):
        out.append(f'<line x1="{left}" x2="{w - right}" y1="{sy(frac):.1f}" y2="{sy(frac):.1f}" class="grid"/>'
                   f'<text x="{left - 6}" y="{sy(frac) + 4:.1f}" text-anchor="end">{frac:.2f}</text>')
    for i in range(5):
        x = xmax * i / 4
        out.append(f'<text x="{sx(x):.1f}" y="{h - bottom + 16}" text-anchor="middle">{x:.1f}</text>')
    out.append(f'<text x="{(left + w - right) / 2:.0f}" y="{h - 6}" text-anchor="middle">verifier calls per '
               f'episode</text><text transform="translate(14 {(top + h - bottom) / 2:.0f}) rotate(-90)" '
               f'text-anchor="middle">success (Wilson {100 * float(summary.get("confidence", 0.95)):g}%)</text>')
    # the frontier: arms that no cheaper (or equally cheap) arm beats on success
    frontier, best = [], -1.0
    for _, x, s in sorted(pts, key=lambda p: (p[1], -float(p[2]["rate"]))):
        if float(s["rate"]) > best:
            frontier.append(f"{sx(x):.1f},{sy(float(s['rate'])):.1f}")
            best = float(s["rate"])
    out.append(f'<polyline class="frontier" points="{" ".join(frontier)}"><title>frontier: no cheaper arm '
               "succeeds more</title></polyline>")
    for arm, x, s in sorted(pts, key=lambda p: p[1]):
        cx, cy = sx(x), sy(float(s["rate"]))
        out.append(f'<g class="pt"><title>{_e(arm)}: {s["k"]}/{s["n"]} = {float(s["rate"]):.3f} '
                   f'[{float(s["ci_low"]):.3f}, {float(s["ci_high"]):.3f}], {x:.2f} calls/ep</title>'
                   f'<line x1="{cx:.1f}" x2="{cx:.1f}" y1="{sy(float(s["ci_low"])):.1f}" '
                   f'y2="{sy(float(s["ci_high"])):.1f}" class="ci"/><circle cx="{cx:.1f}" cy="{cy:.1f}" r="4"/>'
                   f'<text x="{cx + 7:.1f}" y="{cy - 5:.1f}">{_e(arm)}</text></g>')
    out.append("</svg>")
    return f'<figure class="cb"><figcaption>cost-benefit: success against verifier calls per episode</figcaption>' \
           f'{"".join(out)}</figure>'


def _provenance(manifest: Mapping[str, Any] | None, n_records: int, expected: int | None) -> str:
    if manifest is None:
        return '<p class="warn">no manifest.json: this folder\'s provenance is unknown</p>'
    rows = []
    for key in ("command", "git_commit", "git_dirty", "eve_gym_version", "start_time", "created", "hostname"):
        if key in manifest:
            rows.append([_e(key), f"<code>{_e(manifest[key])}</code>"])
    for src in manifest.get("merged_from") or []:
        if isinstance(src, dict):
            m = src.get("manifest") or {}
            rows.append(["merged from", f"<code>{_e(src.get('path'))}</code> ({_e(src.get('records'))} records; "
                                        f"<code>{_e(m.get('command', '?'))}</code>)"])
    resumed = [f"<li><code>{_e(' '.join(map(str, r.get('argv', []))))}</code> at {_e(r.get('time'))}</li>"
               for r in manifest.get("resumed") or [] if isinstance(r, dict)]
    if resumed:
        rows.append(["resumed", f"<details><summary>{len(resumed)} times</summary><ul>{''.join(resumed)}</ul>"
                                "</details>"])
    status = f"{n_records} episodes recorded"
    if expected is not None:
        status += f" of {expected}" + (" (run in progress or incomplete)" if n_records < expected else "")
    rows.append(["status", _e(status)])
    return _table(["", ""], rows, "prov")


def _asset(name: str) -> str:
    return resources.files("eve_gym.reporting").joinpath("report_assets", name).read_text(encoding="utf-8")


def _json_for_script(obj: Any) -> str:
    """JSON safe inside ``<script>`` (no ``</``), NaN and inf as null."""
    try:
        text = json.dumps(obj, ensure_ascii=False, separators=(",", ":"), allow_nan=False)
    except ValueError:  # NOTE: a NaN or inf somewhere; walking the object only then keeps big runs fast
        text = json.dumps(_finite(obj), ensure_ascii=False, separators=(",", ":"), allow_nan=False)
    return text.replace("</", "<\\/").replace("\u2028", "\\u2028").replace("\u2029", "\\u2029")


def _fin(value: Any) -> float | None:
    """A finite float, or None (NaN, inf, missing)."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _episode_rows(records: list[EpisodeRecord], base_arm: str, assets: Mapping[tuple[str, str, int], dict],
                  call_files: Mapping[tuple[str, str, int], list]) -> dict[str, dict[str, Any]]:
    """``{"<task>|<arm>": {"task", "arm", "rows": [...]}}``; a row is one episode (keys in report.js)."""
    base = {(r["task"], int(r["episode_id"])): r for r in records if r["arm"] == base_arm}
    groups: dict[str, dict[str, Any]] = {}
    seen: set[tuple[str, str, int]] = set()
    for r in records:
        key = record_key(r)
        if key in seen:
            continue
        seen.add(key)
        ok = is_success(r)
        partner = base.get((r["task"], int(r["episode_id"]))) if r["arm"] != base_arm else None
        mark = ""
        if partner is not None and is_success(partner) != ok:
            mark = "rescued" if ok else "lost"
        a = assets.get(key, {})
        lat = r["latency"]
        groups.setdefault(f"{r['task']}|{r['arm']}", {"task": r["task"], "arm": r["arm"], "rows": []})["rows"].append({
            "id": int(r["episode_id"]), "seed": int(r["seed"]), "ok": ok, "end": bool(r["success_at_end"]),
            "label": outcome_label(r), "len": int(r["length"]), "trig": int(r["triggers"]),
            "int": int(r["interventions"]), "calls": int(r["verifier_calls"]), "abst": int(r["abstentions"]),
            "fb": int(r["fallbacks"]), "div": int(r["diverged"]), "lat": _fin(lat.get("total_s")),
            "vlat": _fin(lat.get("verify_s")), "stac": _fin(r["stac_max"]), "mark": mark,
            "ev": list(r["events"]), "err": r.get("error"), "video": a.get("video"),
            "cf": call_files.get(key), "ncf": len(a["calls"]) if a.get("calls") is not None else None})
    return groups


def _call_payload(calls: list[dict[str, Any]]) -> dict[str, Any]:
    """One episode's calls for its ``report_files/calls/<n>.js``: prompts de-duplicated."""
    prompts: list[str] = []
    out = []
    for c in calls:
        item = {k: c.get(k) for k in _CALL_FIELDS}
        item["image"] = c.get("image")
        item["image_shared"] = bool(c.get("image_shared"))
        prompt = c.get("prompt")
        if prompt is not None:
            if prompt not in prompts:
                prompts.append(prompt)
            item["prompt"] = prompts.index(prompt)
        meta = c.get("meta") or {}
        item["step"] = meta.get("step") if isinstance(meta, dict) else None
        out.append(item)
    return {"prompts": prompts, "calls": out}


def _write_call_chunks(folder: Path, payloads: list[tuple[Any, list[dict[str, Any]]]]) -> dict[Any, list]:
    """Writes the calls as ``<folder>/<n>.js`` files of about ``CHUNK_BYTES`` each (few files for a big run).

    File n holds ``EVE.calls(n, {"<k>": payload, ...});``. Returns ``{key: [n, "<k>"]}``.
    """
    where: dict[Any, list] = {}
    chunks: list[list[str]] = []
    size = 0
    for i, (key, calls) in enumerate(payloads):
        text = _json_for_script(_call_payload(calls))
        if not chunks or size + len(text) > CHUNK_BYTES:
            chunks.append([])
            size = 0
        chunks[-1].append(f'"{i}":{text}')
        size += len(text)
        where[key] = [len(chunks) - 1, str(i)]
    for n, parts in enumerate(chunks):
        (folder / f"{n}.js").write_text(f"EVE.calls({n},{{{','.join(parts)}}});\n", encoding="utf-8")
    return where


def write_html_report(out_dir: str | os.PathLike[str], records: Iterable[EpisodeRecord] | None = None, *,
                      base_arm: str = "base", page_size: int = 25) -> Path:
    """Writes ``report.html`` and ``report_files/`` of a run directory (see the module docstring).

    Args:
        out_dir: the run (or merged) directory; must exist.
        records: the episode records; read from ``episodes.jsonl`` when None.
        base_arm: the unsteered arm the others are paired with.
        page_size: episode-table rows per page.

    Returns:
        The path of ``report.html``.

    Raises:
        FileNotFoundError: if ``out_dir`` is not a directory.
    """
    out = Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"`out_dir` must be an evaluation folder, got {str(out)!r} (not a directory)")
    run = RunDirectory(out)
    records = run.read_records() if records is None else list(records)
    manifest = run.read_manifest()
    expected = _expected_episodes(manifest)
    in_progress = expected is not None and len(records) < expected
    summary = summarize(records, base_arm=base_arm)
    assets, loose = collect_episodes(out, records, manifest, in_progress=in_progress)

    tmp = Path(tempfile.mkdtemp(prefix=f".{ASSETS_DIR}.", dir=out))
    try:
        os.chmod(tmp, 0o755)  # NOTE: mkdtemp makes it 0700; the folder may be served as it is
        (tmp / "calls").mkdir()
        payloads = [(key, a["calls"]) for key, a in assets.items() if a.get("calls")]
        payloads += [(f"loose{m}", g["calls"]) for m, g in enumerate(loose)]
        where = _write_call_chunks(tmp / "calls", payloads)
        call_files = {key: ref for key, ref in where.items() if isinstance(key, tuple)}
        data = {"groups": _episode_rows(records, base_arm, assets, call_files), "base": base_arm,
                "pageSize": int(page_size), "assets": ASSETS_DIR,
                "loose": [{"task": g["task"], "arm": g["arm"], "note": g["note"], "n": len(g["calls"]),
                           "cf": where[f"loose{m}"]} for m, g in enumerate(loose)]}

        title = f"eve_gym report: {', '.join(summary['tasks']) or 'no episodes yet'}"
        sections = []
        for task in summary["tasks"]:
            sections.append(f'<section class="task" data-task="{_e(task)}"><h2>{_e(task)}</h2>'
                            f"{_cost_benefit_svg(summary, task)}{_sankeys(out, records, summary, task, base_arm)}"
                            "<details><summary>MS-HAB outcome labels</summary>"
                            f"{_failure_table(summary, task)}</details></section>")
        page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_e(title)}</title><style>{_asset("report.css")}</style></head>
<body><header><h1>{_e(title)}</h1>{_provenance(manifest, len(records), expected)}</header>
<main><section id="paired"><h2>Paired comparison with <code>{_e(base_arm)}</code></h2>
<p class="note">Success is <code>success_once</code>; a crashed episode counts as a failure. Pairs share the
episode seed. Rescued: failed under <code>{_e(base_arm)}</code>, succeeded under the arm; lost: the reverse.
Exact McNemar p on the discordant pairs; bold: p &lt; 0.05.</p>{_paired_table(summary)}</section>
{"".join(sections)}
<section id="episodes"><h2>Episodes</h2><p class="note">Click a column to sort, a row to open the episode
(record, video, every verifier call). Links are relative to this folder.</p><div id="episode-tables"></div>
<div id="loose-calls"></div></section>
<aside id="detail" hidden></aside></main>
<script type="application/json" id="eve-data">{_json_for_script(data)}</script>
<script>{_asset("report.js")}</script></body></html>
"""
        final = out / ASSETS_DIR
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    path = out / REPORT_NAME
    fd, tmp_page = tempfile.mkstemp(prefix=f".{REPORT_NAME}.", dir=out)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(page)
    os.chmod(tmp_page, 0o644)
    os.replace(tmp_page, path)
    logger.info("wrote %s (%d episodes, %d with verifier calls)", path, len(records), len(call_files))
    return path


def try_write_html_report(out_dir: str | os.PathLike[str], *, base_arm: str = "base") -> Path | None:
    """:func:`write_html_report`, but a failure is logged and returns None: the page is a by-product
    of an evaluation and must never end one (its records and summary are already written)."""
    try:
        return write_html_report(out_dir, base_arm=base_arm)
    except Exception:  # noqa: BLE001
        logger.exception("could not write %s in %s", REPORT_NAME, out_dir)
        return None
