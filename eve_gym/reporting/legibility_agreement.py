"""Legibility against agreement: does the image-only verifier agree with the oracle more where the image is legible?

Reads the per-call audit records that ``eve-eval legibility-run --pixel`` writes (each pixel probe
call carries the image's legibility figures and both choices: the pixel server's, through the VLM
path, and an oracle's of the same kind on the same input), bins the calls by a legibility figure,
and prints per bin the number of calls and the agreement rate with its Wilson 95 % interval. It
writes the table (Markdown), the numbers (JSON) and a figure (PNG) under ``--out``.

    eve-report legibility-agreement outputs/legibility/PickCube-v1_qpos0.1_pixel \
        outputs/legibility/PushCube-v1_qpos0.1_pixel --out docs/results/legibility_agreement
    eve-report legibility-agreement docs/results/legibility_agreement   # again, from its calls.jsonl

``--out`` also gets ``calls.jsonl``: each call's legibility figures and both choices, no images (what
the second form reads back).

Binned figures: ``min_end_separation_px`` (the smallest distance between two drawn end markers, on
the 512 px frame), ``min_visible`` (the smallest fraction of a drawn path in front of the rendered
scene, depth test) and ``min_path_length_px``. Pivot agreement counts a call as agreeing when the
pixel server picked the candidate the oracle picked; the oracle scores all K candidates, so calls
where its choice was not among the drawn paths (``oracle_in_drawn`` false) cannot agree and are
reported apart.
"""

from __future__ import annotations

import json
from pathlib import Path

from eve_gym.stats import wilson_interval

#: figure -> bin edges (the last bin is open); chosen before looking at the data, around the 20 px goal
BINS = {"min_end_separation_px": (0, 20, 30, 45, 60), "min_visible": (0.0, 0.25, 0.5, 0.75, 1.0),
        "min_path_length_px": (0, 50, 100, 200, 300)}
PROBES = ("pixel-pivot", "pixel-primitive")


def load_calls(folders: list[Path]) -> dict[str, dict[str, list[dict]]]:
    """task -> probe -> the legibility dicts (with ``agree``) of its calls."""
    out: dict[str, dict[str, list[dict]]] = {}
    for folder in folders:
        if (Path(folder) / "calls.jsonl").is_file():  # the compact per-call file this script writes (committed)
            for line in (Path(folder) / "calls.jsonl").read_text().splitlines():
                r = json.loads(line)
                out.setdefault(r["task"], {}).setdefault(r["probe"], []).append(r["legibility"])
            continue
        for f in sorted(Path(folder).glob("verifier_calls/*/verifier_calls.jsonl")):
            task = f.parent.name.rsplit("__", 1)[0]
            for line in f.read_text().splitlines():
                r = json.loads(line)
                leg = r.get("legibility")
                if r.get("verifier") in PROBES and isinstance(leg, dict) and "agree" in leg:
                    out.setdefault(task, {}).setdefault(r["verifier"], []).append(leg)
    if not out:
        raise SystemExit(f"no pixel probe calls (eve-eval legibility-run --pixel) under {[str(f) for f in folders]}")
    return out


def bin_label(edges: tuple, i: int) -> str:
    return f">= {edges[i]:g}" if i == len(edges) - 1 else f"[{edges[i]:g}, {edges[i + 1]:g})"


def binned(calls: list[dict], key: str) -> list[dict]:
    """One row per bin of ``key``: calls, agreeing calls, rate and its Wilson 95 % interval."""
    edges = BINS[key]
    rows = []
    for i in range(len(edges)):
        hi = edges[i + 1] if i + 1 < len(edges) else float("inf")
        sel = [c for c in calls if c.get(key) is not None and edges[i] <= float(c[key]) < hi]
        k, n = sum(bool(c["agree"]) for c in sel), len(sel)
        lo, up = wilson_interval(k, n) if n else (None, None)
        rows.append({"index": i, "bin": bin_label(edges, i), "calls": n, "agree": k, "rate": k / n if n else None,
                     "wilson": [lo, up]})
    return rows


def summarise(data: dict[str, dict[str, list[dict]]]) -> dict:
    res: dict = {}
    for task, probes in sorted(data.items()):
        for probe, calls in sorted(probes.items()):
            entry = {"calls": len(calls), "agree": sum(bool(c["agree"]) for c in calls),
                     "by": {key: binned(calls, key) for key in BINS}}
            if probe == "pixel-pivot":
                drawn = [c for c in calls if c.get("oracle_in_drawn")]
                entry["oracle_in_drawn"] = len(drawn)
                entry["agree_when_drawn"] = sum(bool(c["agree"]) for c in drawn)
                entry["chance_when_drawn"] = (sum(1.0 / max(1, int(c.get("num_paths", 5))) for c in drawn)
                                              / len(drawn)) if drawn else None
            res.setdefault(task, {})[probe] = entry
    return res


def _r(x) -> str:
    return "—" if x is None else f"{x:.2f}"


def markdown(res: dict, command: str) -> str:
    lines = [f"`{command}`", ""]
    for task, probes in res.items():
        for probe, e in probes.items():
            head = f"**{task}, {probe}**: {e['agree']}/{e['calls']} calls agree with the oracle"
            if "oracle_in_drawn" in e:
                head += (f"; the oracle's choice was among the drawn paths in {e['oracle_in_drawn']} calls, of "
                         f"which {e['agree_when_drawn']} agree (uniform among the drawn: "
                         f"{_r(e['chance_when_drawn'])})")
            lines += [head, "", "| figure | bin | calls | agree | rate [Wilson 95%] |", "|---|---|---|---|---|"]
            for key, rows in e["by"].items():
                for r in rows:
                    ci = f" [{_r(r['wilson'][0])}, {_r(r['wilson'][1])}]" if r["calls"] else ""
                    lines.append(f"| `{key}` | {r['bin']} | {r['calls']} | {r['agree']} | {_r(r['rate'])}{ci} |")
            lines.append("")
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    import matplotlib  # noqa: PLC0415  optional extra: report (matplotlib)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415  optional extra: report (matplotlib)

    keys = list(BINS)
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.6), sharey=True)
    for ax, key in zip(axes, keys):
        for task, probes in res.items():
            for probe, e in probes.items():
                rows = [r for r in e["by"][key] if r["calls"]]
                x = [r["index"] for r in rows]
                y = [r["rate"] for r in rows]
                err = [[r["rate"] - r["wilson"][0] for r in rows], [r["wilson"][1] - r["rate"] for r in rows]]
                ax.errorbar(x, y, yerr=err, marker="o" if "pivot" in probe else "s", capsize=3,
                            label=f"{task.split('_')[0]} {probe.split('-')[1]}")
        ax.set_xticks(range(len(BINS[key])), [bin_label(BINS[key], i) for i in range(len(BINS[key]))],
                      rotation=30, fontsize=8)
        ax.set_xlabel(key)
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("agreement with the oracle")
    axes[-1].legend(fontsize=7, loc="upper right")
    fig.suptitle("Image-only (pixel) verifier: agreement with the oracle per call, by legibility", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(folders: list[Path], *, command: str, out: Path | None = None) -> dict:
    """``eve-report legibility-agreement``: prints the table of ``folders``' calls; with ``out``, writes
    legibility_agreement.{md,json,png} and calls.jsonl there."""
    calls = load_calls(folders)
    res = summarise(calls)
    text = markdown(res, command)
    print(text)
    if out:
        out.mkdir(parents=True, exist_ok=True)
        (out / "legibility_agreement.md").write_text(text + "\n")
        (out / "legibility_agreement.json").write_text(json.dumps(res, indent=2) + "\n")
        keep = ("min_end_separation_px", "min_path_separation_px", "min_path_length_px", "min_visible", "num_paths",
                "all_named_in_frame", "pixel_choice", "oracle_choice", "agree", "oracle_in_drawn")
        if not (out / "calls.jsonl").is_file() or all(f != out for f in folders):
            (out / "calls.jsonl").write_text("".join(
                json.dumps({"task": t, "probe": pr, "legibility": {k: c.get(k) for k in keep}}) + "\n"
                for t, probes in sorted(calls.items()) for pr, cs in sorted(probes.items()) for c in cs))
        plot(res, out / "legibility_agreement.png")
    return res
