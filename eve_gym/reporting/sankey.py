"""Sankey diagrams of outcome labels: where each base-policy episode ends up under steering.

Each paired episode (same ``episode_id`` in both arms) is one unit of flow from its outcome label
under ``from_arm`` (left) to its label under ``to_arm`` (right); labels are those of
:func:`eve_gym.reporting.outcomes.outcome_label`. Two renderings:

* :func:`write_sankey_html`: an interactive ``plotly`` Sankey, self-contained (plotly.js inlined,
  about 4 MB), so it opens offline.
* :func:`write_sankey_png`: a static two-column alluvial drawn with matplotlib (Agg), so no
  kaleido or browser is needed: boxes of height proportional to the count, success labels in
  greens, failure labels in reds, crashes in grey, and bands coloured by their destination.

Example:
    >>> from eve_gym.runs import make_record
    >>> records = [make_record(arm="base", task="T", episode_id=0, seed=0, failure_label="drop_failure"),
    ...            make_record(arm="eve", task="T", episode_id=0, seed=0, success_once=True,
    ...                        failure_label="straightforward_success")]
    >>> sankey_counts(records, "T", "base", "eve")
    {('drop_failure', 'straightforward_success'): 1}
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

from eve_gym.reporting.outcomes import ERROR_LABEL, label_is_success, label_order, outcome_label
from eve_gym.runs import EpisodeRecord

__all__ = ["sankey_counts", "write_sankey_html", "write_sankey_png"]

logger = logging.getLogger(__name__)

SankeyCounts = Mapping[tuple[str, str], int]


def sankey_counts(
    records: Iterable[EpisodeRecord], task: str, from_arm: str, to_arm: str
) -> dict[tuple[str, str], int]:
    """Counts of ``(label under from_arm, label under to_arm)`` over the episodes paired on ``episode_id``.

    Only ``task``'s records count; the first record of a repeated key is used. Pairs are ordered by
    the ``episode_id`` at which they first occur.

    Returns:
        ``{(from_label, to_label): count}``; empty when no episode is in both arms.
    """
    left: dict[int, EpisodeRecord] = {}
    right: dict[int, EpisodeRecord] = {}
    for record in records:
        if record["task"] != task:
            continue
        side = left if record["arm"] == from_arm else right if record["arm"] == to_arm else None
        if side is not None:
            side.setdefault(int(record["episode_id"]), record)
    counts: dict[tuple[str, str], int] = {}
    for eid in sorted(left.keys() & right.keys()):
        pair = (outcome_label(left[eid]), outcome_label(right[eid]))
        counts[pair] = counts.get(pair, 0) + 1
    return counts


def _sides(counts: SankeyCounts) -> tuple[list[str], list[str], dict[str, int], dict[str, int]]:
    left: dict[str, int] = {}
    right: dict[str, int] = {}
    for (a, b), n in counts.items():
        left[a] = left.get(a, 0) + int(n)
        right[b] = right.get(b, 0) + int(n)
    return label_order(left), label_order(right), left, right


def _palette(labels: list[str]) -> dict[str, tuple[float, float, float]]:
    """Greens for successes, reds for failures, grey for crashes; shades vary within a group."""
    from matplotlib import colormaps  # noqa: PLC0415  optional extra: report (matplotlib)

    succ = [lab for lab in labels if label_is_success(lab)]
    fail = [lab for lab in labels if not label_is_success(lab) and lab != ERROR_LABEL]
    colours: dict[str, tuple[float, float, float]] = {ERROR_LABEL: (0.55, 0.55, 0.55)}
    for group, cmap in ((succ, colormaps["Greens"]), (fail, colormaps["Reds"])):
        for i, lab in enumerate(group):
            shade = 0.75 if len(group) == 1 else 0.85 - 0.4 * i / (len(group) - 1)
            colours[lab] = tuple(cmap(shade)[:3])  # type: ignore[assignment]
    return colours


def _rgba(rgb: tuple[float, float, float], alpha: float) -> str:
    r, g, b = (int(round(255 * c)) for c in rgb)
    return f"rgba({r},{g},{b},{alpha})"


def write_sankey_html(
    counts: SankeyCounts,
    path: str | os.PathLike[str],
    title: str,
    *,
    from_arm: str = "base",
    to_arm: str = "steered",
) -> Path:
    """Writes an interactive, self-contained plotly Sankey of ``counts`` to ``path`` (HTML).

    Node labels read ``"<arm>: <label> (<count>)"``; hovering a band shows its count.

    Returns:
        The path written.
    """
    import plotly.graph_objects as go  # noqa: PLC0415  optional extra: report (plotly)

    left, right, left_n, right_n = _sides(counts)
    colours = _palette(list(dict.fromkeys(left + right)))
    nodes = [f"{from_arm}: {lab} ({left_n[lab]})" for lab in left] + [
        f"{to_arm}: {lab} ({right_n[lab]})" for lab in right
    ]
    node_colours = [_rgba(colours[lab], 0.9) for lab in left + right]
    index_left = {lab: i for i, lab in enumerate(left)}
    index_right = {lab: len(left) + i for i, lab in enumerate(right)}
    pairs = list(counts.items())
    fig = go.Figure(
        go.Sankey(
            arrangement="snap",
            node={"label": nodes, "color": node_colours, "pad": 14, "thickness": 18},
            link={
                "source": [index_left[a] for (a, _), _ in pairs],
                "target": [index_right[b] for (_, b), _ in pairs],
                "value": [int(n) for _, n in pairs],
                "color": [_rgba(colours[b], 0.4) for (_, b), _ in pairs],
            },
        )
    )
    if not pairs:
        fig.add_annotation(text="no paired episodes", showarrow=False, x=0.5, y=0.5)
    fig.update_layout(title_text=title, font_size=12)
    path = Path(path)
    fig.write_html(str(path), include_plotlyjs=True, full_html=True)
    return path


def _band(ax, x0: float, x1: float, l_top: float, l_bot: float, r_top: float, r_bot: float, colour) -> None:
    """A band from the left interval [l_bot, l_top] at x0 to the right one at x1 (cubic Bézier edges)."""
    from matplotlib.patches import PathPatch  # noqa: PLC0415  optional extra: report (matplotlib)
    from matplotlib.path import Path as MplPath  # noqa: PLC0415  optional extra: report (matplotlib)

    xm = 0.5 * (x0 + x1)
    verts = [
        (x0, l_top),
        (xm, l_top),
        (xm, r_top),
        (x1, r_top),
        (x1, r_bot),
        (xm, r_bot),
        (xm, l_bot),
        (x0, l_bot),
        (x0, l_top),
    ]
    codes = [
        MplPath.MOVETO,
        MplPath.CURVE4,
        MplPath.CURVE4,
        MplPath.CURVE4,
        MplPath.LINETO,
        MplPath.CURVE4,
        MplPath.CURVE4,
        MplPath.CURVE4,
        MplPath.CLOSEPOLY,
    ]
    ax.add_patch(PathPatch(MplPath(verts, codes), facecolor=colour, edgecolor="none", alpha=0.45))


def _column(
    labels: list[str], totals: Mapping[str, int], scale: float, gap: float, top: float
) -> dict[str, float]:
    """Top y of each box, stacked downwards from ``top``."""
    tops, y = {}, top
    for lab in labels:
        tops[lab] = y
        y -= totals[lab] * scale + gap
    return tops


def write_sankey_png(
    counts: SankeyCounts,
    path: str | os.PathLike[str],
    title: str,
    *,
    from_arm: str = "base",
    to_arm: str = "steered",
    dpi: int = 120,
) -> Path:
    """Draws ``counts`` as a two-column alluvial with matplotlib and writes it to ``path`` (PNG).

    Left boxes are ``from_arm``'s labels and right boxes ``to_arm``'s, each of height proportional to
    its count and labelled ``"<label> (<count>)"``; a band of width proportional to the count joins
    the two labels of each pair. Bands leave and enter their boxes in the order of the boxes on the
    other side, which keeps crossings few.

    Returns:
        The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415  optional extra: report (matplotlib)
    from matplotlib.figure import Figure  # noqa: PLC0415  optional extra: report (matplotlib)
    from matplotlib.patches import Rectangle  # noqa: PLC0415  optional extra: report (matplotlib)

    left, right, left_n, right_n = _sides(counts)
    colours = _palette(list(dict.fromkeys(left + right)))
    rows = max(len(left), len(right), 1)
    fig = Figure(figsize=(11.0, max(4.0, 0.45 * rows + 2.0)), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, 0.92))
    ax.set_xlim(0.0, 1.0)
    ax.set_ylim(0.0, 1.0)
    ax.axis("off")
    fig.suptitle(title, fontsize=12)
    x_left, x_right, width, top, bottom = 0.30, 0.67, 0.03, 0.93, 0.03
    ax.text(x_left + width / 2, 0.975, from_arm, ha="center", va="center", fontsize=11, weight="bold")
    ax.text(x_right + width / 2, 0.975, to_arm, ha="center", va="center", fontsize=11, weight="bold")
    total = sum(int(n) for n in counts.values())
    if total == 0:
        ax.text(0.5, 0.5, "no paired episodes", ha="center", va="center", fontsize=12)
    else:
        gap = 0.025 if rows > 1 else 0.0
        scale = (top - bottom - gap * (rows - 1)) / total
        left_top = _column(left, left_n, scale, gap, top)
        right_top = _column(right, right_n, scale, gap, top)
        for labels, tops, totals, x, side in (
            (left, left_top, left_n, x_left, "left"),
            (right, right_top, right_n, x_right, "right"),
        ):
            for lab in labels:
                h = totals[lab] * scale
                ax.add_patch(
                    Rectangle((x, tops[lab] - h), width, h, facecolor=colours[lab], edgecolor="black", lw=0.6)
                )
                tx, ha = (x - 0.01, "right") if side == "left" else (x + width + 0.01, "left")
                ax.text(tx, tops[lab] - h / 2, f"{lab} ({totals[lab]})", ha=ha, va="center", fontsize=9)
        # Stack bands inside each box in the order of the boxes they lead to (or come from).
        out_y = dict(left_top)
        in_y = dict(right_top)
        order_r = {lab: i for i, lab in enumerate(right)}
        order_l = {lab: i for i, lab in enumerate(left)}
        pairs = sorted(counts.items(), key=lambda kv: (order_l[kv[0][0]], order_r[kv[0][1]]))
        starts = {}
        for (a, b), n in pairs:
            starts[(a, b)] = out_y[a]
            out_y[a] -= int(n) * scale
        for (a, b), n in sorted(counts.items(), key=lambda kv: (order_r[kv[0][1]], order_l[kv[0][0]])):
            h = int(n) * scale
            l_top = starts[(a, b)]
            _band(ax, x_left + width, x_right, l_top, l_top - h, in_y[b], in_y[b] - h, colours[b])
            in_y[b] -= h
    path = Path(path)
    fig.savefig(str(path), format="png", dpi=dpi, facecolor="white")
    return path
