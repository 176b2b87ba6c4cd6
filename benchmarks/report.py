"""Joins the benchmarks' JSON outputs into ``benchmarks/results.json`` and the table in ``benchmarks/README.md``.

    python benchmarks/report.py outputs/bench        # run_all.py calls it after the benchmarks
"""
from __future__ import annotations

import json
import sys
from datetime import datetime, timezone
from pathlib import Path

HERE = Path(__file__).resolve().parent
BEGIN, END = "<!-- results:begin (benchmarks/report.py) -->", "<!-- results:end -->"


def _load(folder: Path, name: str) -> dict | None:
    p = folder / f"{name}.json"
    return json.loads(p.read_text()) if p.is_file() else None


def _mark(ok: bool) -> str:
    return "met" if ok else "**missed**"


def rows(folder: Path) -> tuple[list[list[str]], dict]:
    out: list[list[str]] = []
    res: dict = {}
    s = _load(folder, "bench_sampling")
    if s:
        res["sampling"] = s
        for r in s["rows"]:
            if r["threads"] != 1:
                continue
            out.append([f"1. K={r['K']} in one call vs {r['K']} calls ({r['policy_type']}, 1 thread)",
                        f"{r['speedup_cpu']:.1f}x CPU ({r['batched_cpu_s'] * 1e3:.0f} vs "
                        f"{r['looped_cpu_s'] * 1e3:.0f} ms); {r['speedup_wall']:.1f}x wall",
                        f">= 5x: {_mark(r['speedup_cpu'] >= 5)}", "-"])
    st = _load(folder, "bench_steering")
    if st:
        res["steering"] = st
        c = st["steering"]["stages"]["cpu"]
        stages = ", ".join(f"{k} {v * 1e3:.1f}" for k, v in c["stages_s"].items())
        out.append(["2. steered replan over a nominal replan (VLM wait excluded), K=40",
                    f"{c['ratio_vs_nominal']:.2f}x ({c['steered_replan_s'] * 1e3:.0f} vs "
                    f"{c['nominal_replan_s'] * 1e3:.0f} ms CPU); {c['ratio_vs_monitored']:.2f}x the monitored base arm "
                    f"({c['monitored_replan_s'] * 1e3:.0f} ms). Stages, ms CPU: {stages}",
                    f"<= 2x: {_mark(c['ratio_vs_nominal'] <= 2)} (vs the monitored base arm: "
                    f"{_mark(c['ratio_vs_monitored'] <= 2)})",
                    "3.59 s per verified step, 8B VLM (VLM included)"])
        e = st["ensemble"]
        out.append([f"3. ensemble verify time over its slowest verifier (server L = {e['latency_s']} s)",
                     f"{e['ratio_vs_slowest']:.2f}x ({e['ensemble_verify_s']:.2f} s vs pivot {e['pivot_verify_s']:.2f},"
                     f" primitive {e['primitive_verify_s']:.2f})", f"<= 1.2x: {_mark(e['ratio_vs_slowest'] <= 1.2)}",
                     "-"])
    t = _load(folder, "bench_throughput")
    if t:
        res["throughput"] = t
        parts = [f"{r['envs']}: {r['responses_per_s']:.2f}/s = {r['ratio']:.2f} of ideal "
                 f"({r['ratio_vs_min_ideal_ceiling']:.2f} of min(ideal, CPU ceiling {r['cpu_ceiling']:.2f}/s))"
                 for r in t["rows"]]
        last = t["rows"][-1]
        first = t["rows"][0]
        out.append([f"4. responses/s of the steered stack vs envs in flight (L = {t['latency_s']} s, "
                    f"C = {t['concurrency']}, J = 2, K = {t['num_candidates']})",
                    "; ".join(parts) + f"; {last['responses_per_s'] / max(first['responses_per_s'], 1e-9):.1f}x from "
                    f"{first['envs']} to {last['envs']} envs",
                    f">= 0.8 of ideal at {last['envs']}: {_mark(last['ratio'] >= 0.8)}",
                    "0.04 -> 0.12 responses/s from 1 to 40 envs (3x)"])
    v = _load(folder, "bench_verifiers")
    if v:
        res["endpoints"] = v
        parts = [f"{r['endpoints']}: {r['wall_s']:.2f} s ({r['speedup']:.2f}x, ideal {r['ideal_speedup']:.0f}x)"
                 for r in v["rows"]]
        last = v["rows"][-1]
        out.append([f"5. endpoints, each C = {v['concurrency']}, L = {v['latency_s']} s, {last['calls']} calls",
                    "; ".join(parts), f">= 5x with {last['endpoints']}: {_mark(last['speedup'] >= 5)}",
                    "3.0x from 1 to 6 vLLM servers"])
    mem_parts = []
    if st:
        one = st["steering"]
        mem_parts.append(f"one steered env (its process): {one['rss_one_steered_env_mb']:.0f} MB "
                         f"({one['rss_before_mb']:.0f} MB before the env and policy were built)")
    if t:
        mem = t["memory_mb"]
        mem_parts.append("N envs in one process: " + ", ".join(f"{k}: {v:.0f} MB" for k, v in mem.items()
                                                               if k != "before")
                         + f" ({t['per_extra_env_mb']:.0f} MB per extra env)")
    if mem_parts:
        out.append(["6. resident memory", "; ".join(mem_parts), "-", "-"])
    return out, res


def main(folder: str) -> None:
    table, res = rows(Path(folder))
    m = next((r.get("machine") for r in res.values() if isinstance(r, dict) and r.get("machine")), {})
    files = list(Path(folder).glob("*.json"))  # when the figures were measured, not when this ran
    when = max((f.stat().st_mtime for f in files), default=datetime.now(timezone.utc).timestamp())
    stamp = datetime.fromtimestamp(when, timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    (HERE / "results.json").write_text(json.dumps({"measured": stamp, "machine": m, **res}, indent=1) + "\n")
    lines = [BEGIN, "", f"Measured {stamp} by `make bench` on: {m.get('cpu', '?')}, {m.get('nproc', '?')} cores "
             f"(1-min load average {m.get('load_avg_1min', '?')} at the start: the machine is shared), torch "
             f"{m.get('torch', '?')}. Raw numbers: `benchmarks/results.json`.", "",
             "| figure | ours | target | paper |", "|---|---|---|---|"]
    lines += ["| " + " | ".join(c.replace("|", "/") for c in r) + " |" for r in table]
    lines += ["", END]
    readme = HERE / "README.md"
    text = readme.read_text() if readme.is_file() else f"# Benchmarks\n\n{BEGIN}\n{END}\n"
    if BEGIN in text and END in text:
        text = text[:text.index(BEGIN)] + "\n".join(lines) + text[text.index(END) + len(END):]
    else:
        text += "\n" + "\n".join(lines) + "\n"
    readme.write_text(text)
    print("\n".join(lines[4:-2]))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "outputs/bench")
