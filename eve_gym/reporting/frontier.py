"""The cost-benefit frontier of when to ask: success gain against verifier calls, one point per arm.

    eve-report frontier FOLDER... [--out docs/results/frontier] [--base base] [--full always]

Reads the ``episodes.jsonl`` of one or more eve-eval run folders (when a (task, arm, episode) is in
several, the first folder named wins; crashed episodes are left out) and writes, under ``--out``:

* ``frontier.md``: per task, one row per arm: k/n, the paired success difference to ``--base`` and
  its exact McNemar p, verifier calls and trigger firings per episode, the share of the
  every-replan (``--full``) gain and calls, and the paired difference and McNemar p against the
  *matched random arm* (the ``random*`` arm whose calls per episode are closest: the blind control
  a trigger must beat);
* ``frontier.json``: the same numbers;
* ``frontier.png`` (matplotlib) and ``frontier.html`` (plotly, hover for the numbers): success
  difference against calls per episode, one panel per task, the blind schedules drawn as lines.

The issue-13 goal is marked per row: >= 90 % of the every-replan gain at <= 40 % of its calls, and
better than the matched random arm with McNemar p < 0.05.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from eve_gym.metrics import mcnemar_exact
from eve_gym.reporting.figures import replans
from eve_gym.reporting.tables import folder_labels  # the one --label syntax, shared with the tables
from eve_gym.runs import RunDirectory

#: trigger family of an arm name (colour and legend of the plot); first match wins
FAMILIES = (("base", r"^base$"), ("every replan", r"^always$"), ("random (blind)", r"^random"),
            ("reference hold", r"^(always|event|every\d+).*_hold$"), ("event (before the grasp)", r"^event"),
            ("one verifier, every replan", r"^always_(pivot|primitive)$"),
            ("fixed rate (blind)", r"^fixed_rate"), ("first n (blind)", r"^first\d"),
            ("budget", r"^budget"), ("dispersion", r"^dispersion"), ("FIPER", r"^fiper"),
            ("STAC cumulative", r"^cumulative"), ("STAC per-step", r"^(alg1|thr)"), ("progress", r"^progress"),
            ("extended hold", r"^(always|event|every\d+).*_extend$"), ("other", r".*"))
BLIND = ("random (blind)", "fixed rate (blind)", "first n (blind)")
#: an arm name is <trigger><kind>: the kind (verifiers, hold: "_pivot_hold") pairs an arm with the random arms
#: of the same kind, the control that differs from it only in *when* it asks
TRIGGER_PREFIX = re.compile(r"^(always|event|fiper|every\d+|random_every\d+|random[\d.]+|first\d+|fixed_rate\d*|"
                            r"budget\d+|dispersion[\d.]*|cumulative(?:_thr[\d.]+)?|thr[\d.]+|alg1)")
#: arms named for what they are, not how they ask: the name of the same arm in the trigger-prefix scheme
#: (``ensemble`` is ``always_hold`` since 2026-12-16; records from before show it as ``alg1`` with --label;
#: ``fiper`` is the ensemble's kind asked by the FIPER trigger)
ALIASES = {"ensemble": "always_hold", "fiper": "fiper_hold"}


def kind(arm: str) -> str | None:
    """The part of an arm name after its trigger (``always_pivot_hold`` -> ``_pivot_hold``); None if no trigger."""
    arm = ALIASES.get(arm, arm)
    m = TRIGGER_PREFIX.match(arm)
    return arm[m.end():] if m else None


def family(arm: str) -> str:
    arm = ALIASES.get(arm, arm)
    return next(name for name, pat in FAMILIES if re.search(pat, arm))


def matched_random(records: list[dict], task: str, arm: str, *, rows: int = 8, grid: float = 0.05) -> tuple[str, float]:
    """``(name, p)``: the same-kind random control of a triggered arm at matched asks (FIPER's, issue 37).

    ``p`` is the arm's asks per replan on ``task`` (its records' ``triggers`` over ceil(length / ``rows``), the
    replans an episode of that length has; crashed episodes left out), rounded to ``grid`` within
    [grid, 1 - grid]; the control is ``random{p}`` followed by the arm's kind (``fiper_pivot_hold`` ->
    ``random0.15_pivot_hold``): Bernoulli(p) asks with the same verifiers and hold, differing only in when.

    >>> recs = [{"task": "T", "arm": "fiper_pivot_hold", "length": 80, "triggers": 2, "error": None}] * 3
    >>> matched_random(recs, "T", "fiper_pivot_hold")  # 6 asks over 30 replans
    ('random0.2_pivot_hold', 0.2)
    """
    k = kind(arm)
    if k is None:
        raise ValueError(f"{arm!r} is not named <trigger><kind> (frontier.TRIGGER_PREFIX): no same-kind random arm")
    if rows < 1 or not 0 < grid < 0.5:
        raise ValueError(f"rows must be >= 1 and grid in (0, 0.5), got rows={rows}, grid={grid}")
    mine = [r for r in records if r["task"] == task and r["arm"] == arm and not r.get("error")]
    if not mine:
        raise ValueError(f"no {arm!r} episodes on {task}")
    rate = sum(int(r["triggers"]) for r in mine) / sum(replans(r, rows) for r in mine)
    steps = round(1 / grid)
    p = min(steps - 1, max(1, round(rate / grid))) / steps
    return f"random{p:g}{k}", p


def load(folders: list[Path], labels: dict[str, dict[str, str]] | None = None) -> dict[str, dict[str, dict[int, dict]]]:
    """task -> arm -> episode_id -> record, the first folder holding a key winning; errors dropped.

    ``labels``: folder name ("" = every folder) -> {recorded arm name: the name to show} (``--label``,
    :func:`eve_gym.reporting.tables.parse_labels`).
    """
    out: dict[str, dict[str, dict[int, dict]]] = {}
    for folder in folders:
        records = RunDirectory(folder).read_records()
        if not records:
            raise SystemExit(f"{folder}: no episodes.jsonl records")
        names = folder_labels(labels, folder)
        for r in records:
            if r.get("error"):
                continue
            arm = names.get(r["arm"], r["arm"])
            out.setdefault(r["task"], {}).setdefault(arm, {}).setdefault(int(r["episode_id"]), r)
    return out


def _ok(r: dict) -> bool:
    return bool(r["success_once"])


def _paired(a: dict[int, dict], b: dict[int, dict]) -> dict:
    """Paired difference (rate of ``a`` - rate of ``b``) and exact McNemar on their shared episodes."""
    ids = sorted(set(a) & set(b))
    if not ids:
        return {"diff": None, "p_value": None, "rescued": 0, "lost": 0, "n_pairs": 0}
    sa = np.array([_ok(a[i]) for i in ids])
    sb = np.array([_ok(b[i]) for i in ids])
    m = mcnemar_exact(sb, sa)
    return {"diff": float(sa.mean() - sb.mean()), "p_value": m["p_value"], "rescued": m["rescued"],
            "lost": m["lost"], "n_pairs": m["n_pairs"]}


def frontier(data: dict[str, dict[str, dict[int, dict]]], *, base: str = "base", full: str = "always",
             gain_share: float = 0.9, call_share: float = 0.4, alpha: float = 0.05) -> dict[str, list[dict]]:
    """task -> one row per arm (see the module docstring), arms sorted by calls per episode."""
    out: dict[str, list[dict]] = {}
    for task, arms in data.items():
        if base not in arms:
            raise SystemExit(f"{task}: no {base!r} arm to pair with (name its run folder)")
        rows = []
        for arm, eps in arms.items():
            recs = list(eps.values())
            rows.append({"arm": arm, "family": family(arm), "k": int(sum(_ok(r) for r in recs)), "n": len(recs),
                         "rate": float(np.mean([_ok(r) for r in recs])),
                         "calls_per_ep": float(np.mean([r["verifier_calls"] for r in recs])),
                         "triggers_per_ep": float(np.mean([r["triggers"] for r in recs])),
                         "interventions_per_ep": float(np.mean([r["interventions"] for r in recs])),
                         "vs_base": _paired(eps, arms[base]) if arm != base else None})
        by = {r["arm"]: r for r in rows}
        randoms = [r for r in rows if r["family"] == "random (blind)"]
        ref = by.get(full)
        for r in rows:
            r["matched_random"] = r["vs_random"] = r["kind_random"] = r["vs_kind_random"] = None
            if randoms and r["family"] != "random (blind)" and r["arm"] != base:
                m = min(randoms, key=lambda x: abs(x["calls_per_ep"] - r["calls_per_ep"]))
                r["matched_random"] = m["arm"]
                r["vs_random"] = _paired(arms[r["arm"]], arms[m["arm"]])
                same = [x for x in randoms if kind(x["arm"]) == kind(r["arm"])]
                if same and kind(r["arm"]) is not None:  # same kind (verifiers, hold), closest in calls
                    m = min(same, key=lambda x: abs(x["calls_per_ep"] - r["calls_per_ep"]))
                    r["kind_random"] = m["arm"]
                    r["vs_kind_random"] = _paired(arms[r["arm"]], arms[m["arm"]])
            r["gain_share"] = r["call_share"] = None
            full_gain = ref and ref["vs_base"] and ref["vs_base"]["diff"]
            if ref is not None and r["vs_base"] is not None and full_gain and full_gain > 0:
                r["gain_share"] = r["vs_base"]["diff"] / full_gain
                r["call_share"] = r["calls_per_ep"] / ref["calls_per_ep"] if ref["calls_per_ep"] > 0 else None
            r["goal"] = bool(r["gain_share"] is not None and r["call_share"] is not None
                             and r["gain_share"] >= gain_share and r["call_share"] <= call_share
                             and r["vs_random"] is not None and (r["vs_random"]["diff"] or 0) > 0
                             and r["vs_random"]["p_value"] is not None and r["vs_random"]["p_value"] < alpha)
        out[task] = sorted(rows, key=lambda r: (r["arm"] != base, r["calls_per_ep"], r["arm"]))
    return out


def _f(x, spec: str = ".2f", none: str = "—") -> str:
    return none if x is None else format(x, spec)


def _p(x) -> str:
    return "—" if x is None else (f"{x:.2e}" if x < 1e-3 else f"{x:.4f}")


def markdown(table: dict[str, list[dict]], command: str) -> str:
    lines = [f"`{command}`", ""]
    for task, rows in table.items():
        lines += [f"**{task}**", "",
                  "| arm | k/n | Δ vs base | p vs base | calls/ep | asks/ep | gain share | call share | "
                  "matched random | Δ vs random | p vs random | same-kind random | Δ | p | goal |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            vb, vr, vk = r["vs_base"] or {}, r["vs_random"] or {}, r["vs_kind_random"] or {}
            pairs = f" ({vr['n_pairs']} pairs)" if vr else ""
            lines.append(
                f"| `{r['arm']}` | {r['k']}/{r['n']} | {_f(vb.get('diff'), '+.2f')} | {_p(vb.get('p_value'))} | "
                f"{r['calls_per_ep']:.1f} | {r['triggers_per_ep']:.1f} | {_f(r['gain_share'], '.0%')} | "
                f"{_f(r['call_share'], '.0%')} | {r['matched_random'] or '—'} | "
                f"{_f(vr.get('diff'), '+.2f')}{pairs} | "
                f"{_p(vr.get('p_value'))} | {r['kind_random'] or '—'} | {_f(vk.get('diff'), '+.2f')} | "
                f"{_p(vk.get('p_value'))} | {'yes' if r['goal'] else ''} |")
        lines.append("")
    lines.append("Δ: paired success difference on the shared seeds; p: exact McNemar. calls/ep: verifier calls "
                 "per episode (all verifiers); asks/ep: trigger firings. Shares are of the every-replan arm's gain "
                 "and calls. Matched random: the random arm closest in calls; same-kind random: the random arm "
                 "with the same verifiers and hold (the arm name after its trigger), closest in calls, which "
                 "differs only in when it asks. Goal: gain share >= 90 %, call share <= 40 %, better than the "
                 "matched random arm (p < 0.05).")
    return "\n".join(lines) + "\n"


def _colours() -> dict[str, str]:
    names = [n for n, _ in FAMILIES]
    palette = ["#000000", "#d62728", "#7f7f7f", "#e31a1c", "#6a3d9a", "#fb9a99", "#bcbd22", "#17becf",
               "#9467bd", "#2ca02c", "#33a02c", "#1f77b4", "#ff7f0e", "#8c564b", "#a6761d", "#e377c2"]
    return dict(zip(names, palette))


def plot_png(table: dict[str, list[dict]], path: Path) -> None:
    import matplotlib  # noqa: PLC0415  optional extra: report (matplotlib)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415  optional extra: report (matplotlib)

    colours = _colours()
    fig, axes = plt.subplots(1, len(table), figsize=(6.5 * len(table), 5), squeeze=False)
    for ax, (task, rows) in zip(axes[0], table.items()):
        for fam in dict.fromkeys(r["family"] for r in rows):
            pts = sorted((r for r in rows if r["family"] == fam), key=lambda r: r["calls_per_ep"])
            xs = [r["calls_per_ep"] for r in pts]
            ys = [(r["vs_base"] or {}).get("diff") or 0.0 for r in pts]
            ax.plot(xs, ys, color=colours[fam], label=fam, linestyle="--" if fam in BLIND else "none",
                    marker="*" if fam == "every replan" else "o", markersize=11 if fam == "every replan" else 6)
            for r, x, y in zip(pts, xs, ys):
                ax.annotate(r["arm"], (x, y), textcoords="offset points", xytext=(3, 3), fontsize=7)
        ax.axhline(0.0, color="#999999", lw=0.8)
        ax.set_title(task)
        ax.set_xlabel("verifier calls per episode")
        ax.set_ylabel("success difference vs base (paired)")
        ax.grid(alpha=0.3)
    handles: dict[str, object] = {}
    for ax in axes[0]:
        for h, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, h)
    fig.tight_layout(rect=(0, 0, 0.86, 1))
    fig.legend(list(handles.values()), list(handles), fontsize=8, loc="center right")
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_html(table: dict[str, list[dict]], path: Path) -> None:
    import plotly.graph_objects as go  # noqa: PLC0415  optional extra: report (plotly)
    from plotly.subplots import make_subplots  # noqa: PLC0415  optional extra: report (plotly)

    colours = _colours()
    fig = make_subplots(rows=1, cols=len(table), subplot_titles=list(table))
    shown: set[str] = set()
    for col, (_task, rows) in enumerate(table.items(), start=1):
        for fam in dict.fromkeys(r["family"] for r in rows):
            pts = sorted((r for r in rows if r["family"] == fam), key=lambda r: r["calls_per_ep"])
            hover = [f"{r['arm']}<br>{r['k']}/{r['n']} success<br>Δ vs base "
                     f"{_f((r['vs_base'] or {}).get('diff'), '+.2f')}"
                     f" (p {_p((r['vs_base'] or {}).get('p_value'))})<br>calls/ep {r['calls_per_ep']:.1f}, asks/ep "
                     f"{r['triggers_per_ep']:.1f}<br>vs {r['matched_random'] or '—'}: "
                     f"{_f((r['vs_random'] or {}).get('diff'), '+.2f')} (p {_p((r['vs_random'] or {}).get('p_value'))})"
                     for r in pts]
            fig.add_trace(go.Scatter(
                x=[r["calls_per_ep"] for r in pts], y=[(r["vs_base"] or {}).get("diff") or 0.0 for r in pts],
                mode="lines+markers+text" if fam in BLIND else "markers+text", text=[r["arm"] for r in pts],
                textposition="top right", textfont={"size": 9}, hovertext=hover, hoverinfo="text", name=fam,
                legendgroup=fam, showlegend=fam not in shown,
                line={"dash": "dash", "color": colours[fam]}, marker={"color": colours[fam], "size": 9}),
                row=1, col=col)
            shown.add(fam)
        fig.update_xaxes(title_text="verifier calls per episode", row=1, col=col)
        fig.update_yaxes(title_text="success difference vs base", row=1, col=col)
    fig.update_layout(title="When to ask: success gain against verifier calls", height=520, width=650 * len(table))
    fig.write_html(path, include_plotlyjs="cdn", full_html=True)


def compute(folders: list[Path], *, base: str = "base", full: str = "always", arms: list[str] | None = None,
            labels: dict[str, dict[str, str]] | None = None) -> dict:
    """The frontier rows of ``folders`` (:func:`frontier`), only ``arms`` (and base, full and the shown names of
    ``labels``) when given."""
    labels = labels or {}
    data = load(folders, labels)
    if arms:
        shown = {v for names in labels.values() for v in names.values()}
        keep = set(arms) | shown | {base, full}
        data = {t: {a: e for a, e in row.items() if a in keep} for t, row in data.items()}
    return frontier(data, base=base, full=full)


def write(folders: list[Path], out: Path, *, command: str, base: str = "base", full: str = "always",
          arms: list[str] | None = None, plots: bool = True,
          labels: dict[str, dict[str, str]] | None = None) -> dict:
    """``eve-report frontier``: the frontier of ``folders`` into ``out`` (frontier.md / .json, and the plots unless
    ``plots`` is false); prints the table and returns its numbers. ``command`` is the line written beside them."""
    table = compute(folders, base=base, full=full, arms=arms, labels=labels)
    out.mkdir(parents=True, exist_ok=True)
    (out / "frontier.md").write_text(markdown(table, command))
    (out / "frontier.json").write_text(json.dumps({"command": command, "tasks": table}, indent=1, allow_nan=False))
    if plots:
        plot_png(table, out / "frontier.png")
        plot_html(table, out / "frontier.html")
    print(markdown(table, command))
    return table
