"""Soak: one long eve-eval run (``--workers 2``) against a mixed-fault loopback VLM, with periodic worker kills.

Runs ``--episodes`` episodes of one cheap steered arm (PickCube-v1, 8 steps, no scene rebuild, verifiers asked
at every replan) through :func:`eve_gym.eval.evaluate.run_eval`, the VLM being a loopback
:class:`~eve_gym.testing.vlm_server.ScriptedVLMServer` whose replies cycle through valid, fenced,
malformed, invalid-choice, HTTP 500 and hanging answers. Every ``--kill-every`` recorded episodes
one worker process is killed (SIGKILL, the youngest, so that the oldest lives through the run and its
memory can be followed). A sampler thread reads, every
``--sample-every`` recorded episodes, each worker's resident memory and open file descriptors and
the driver's (``/proc``). At the end it checks: one record per episode, no duplicate key, each
killed worker's episode an error record; and it prints (``--json``: writes) the samples, the
growth of worker RSS and of open fds from the first sample at or after ``--warmup`` episodes to the
last, and the wall time.

    python benchmarks/soak.py --episodes 1000 --kill-every 100 --out outputs/soak --json benchmarks/soak.json

Not a test (``tests/eval/test_soak.py`` runs a small one); figures in benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))  # _common, when imported from elsewhere (the test)
from _common import machine  # noqa: E402

MIXED = (
    "valid",
    "fenced",
    "valid",
    "malformed",
    "valid",
    "invalid_choice",
    "prose",
    "http500",
    "valid",
    "trailing_comma",
    "valid",
    "hang",
)
"""The VLM server's reply script, cycled: about one reply in two a fault (the hang outlasts the client timeout)."""


def _proc(pid: int) -> dict[str, float] | None:
    """Resident memory (MiB) and open file descriptors of ``pid``; None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, ValueError):
        return None
    kib = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:")), None)
    if kib is None:  # a zombie: it exited, its parent (the fork server) has not reaped it yet
        return None
    return {"rss_mb": round(kib / 1024, 1), "fds": fds}


def _children(pid: int) -> list[int]:
    """The child processes of ``pid`` (every thread's)."""
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            out += [int(p) for p in Path(f"/proc/{pid}/task/{task}/children").read_text().split()]
        except OSError:
            continue
    return sorted(set(out))


def _cmdline(pid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return None


def worker_pids() -> list[int]:
    """This process's pool workers: its fork server's children (or its spawned ones), not its resource tracker."""
    out = []
    for pid in _children(os.getpid()):
        cmd = _cmdline(pid)
        if cmd is None or "resource_tracker" in cmd:
            continue
        if "forkserver" in cmd:  # the workers are forked by this process's fork server (a zombie is no worker)
            try:
                out += [w for w in _children(pid) if _proc(w) is not None]
            except OSError:
                continue
        elif "spawn_main" in cmd:
            out.append(pid)
    return sorted(out)


class _Quiet:
    """A ScriptedVLMServer that counts requests instead of keeping them (a soak sends thousands of images)."""

    def __new__(cls, *args, **kwargs):
        from eve_gym.testing.vlm_server import ScriptedVLMServer

        class QuietServer(ScriptedVLMServer):
            count = 0

            def record(self, entry: dict[str, Any]) -> None:
                QuietServer.count += 1

        return QuietServer(*args, **kwargs)


class Monitor(threading.Thread):
    """Samples workers and driver every ``sample_every`` records; kills the youngest worker every ``kill_every``."""

    def __init__(self, episodes_path: Path, *, sample_every: int, kill_every: int) -> None:
        super().__init__(daemon=True, name="soak-monitor")
        self.path, self.sample_every, self.kill_every = episodes_path, sample_every, kill_every
        self.samples: list[dict[str, Any]] = []
        self.kills: list[dict[str, int]] = []
        self.born: dict[int, int] = {}  # worker pid -> records done when first seen
        self.stop = threading.Event()

    def done(self) -> int:
        try:
            with self.path.open("rb") as f:
                return f.read().count(b"\n")
        except OSError:
            return 0

    def run(self) -> None:
        next_sample, next_kill = 0, self.kill_every
        while not self.stop.wait(0.25):
            n = self.done()
            pids = worker_pids()
            for pid in pids:
                self.born.setdefault(pid, n)
            if n >= next_sample and pids:
                self.samples.append(
                    {
                        "episodes": n,
                        "time": time.time(),
                        "workers": {str(p): {**(_proc(p) or {}), "born_at": self.born[p]} for p in pids},
                        "driver": _proc(os.getpid()),
                    }
                )
                next_sample = (n // self.sample_every + 1) * self.sample_every
            if self.kill_every and n >= next_kill and pids:
                victim = max(pids, key=lambda p: self.born[p])  # the youngest: the oldest lives through the run
                try:
                    os.kill(victim, signal.SIGKILL)
                    self.kills.append({"pid": victim, "at_episode": n})
                except ProcessLookupError:
                    pass
                next_kill = (n // self.kill_every + 1) * self.kill_every


def _growth(samples: list[dict[str, Any]], warmup: int) -> dict[str, Any]:
    """RSS and fd growth from the first sample at or after ``warmup`` records to the last one.

    Worker RSS is compared per surviving worker (the same pid in both samples); where none lived
    that long, the mean over the live workers is compared. The driver is one process throughout.
    """
    later = [s for s in samples if s["episodes"] >= warmup]
    if len(later) < 2:
        return {"note": f"fewer than two samples after {warmup} episodes"}
    a, b = later[0], later[-1]
    same = sorted(set(a["workers"]) & set(b["workers"]))
    if same:
        ra = sum(a["workers"][p]["rss_mb"] for p in same) / len(same)
        rb = sum(b["workers"][p]["rss_mb"] for p in same) / len(same)
        basis = f"the same worker pid(s) {same}"
    else:
        ra = sum(w["rss_mb"] for w in a["workers"].values()) / len(a["workers"])
        rb = sum(w["rss_mb"] for w in b["workers"].values()) / len(b["workers"])
        basis = "the mean of the live workers (none lived through both samples)"
    wf = lambda s: max(w["fds"] for w in s["workers"].values())  # noqa: E731
    return {
        "from_episode": a["episodes"],
        "to_episode": b["episodes"],
        "worker_rss_mb": [round(ra, 1), round(rb, 1)],
        "worker_rss_growth": round(rb / ra - 1, 4),
        "worker_rss_basis": basis,
        "worker_fds_max": [wf(a), wf(b)],
        "driver_rss_mb": [a["driver"]["rss_mb"], b["driver"]["rss_mb"]],
        "driver_fds": [a["driver"]["fds"], b["driver"]["fds"]],
    }


def soak(
    *,
    episodes: int,
    out: str,
    workers: int = 2,
    kill_every: int = 100,
    sample_every: int = 50,
    warmup: int = 100,
    max_episode_steps: int = 8,
    episode_timeout_s: float = 300.0,
) -> dict[str, Any]:
    """Runs the soak and returns its figures and checks (see the module docstring)."""
    from eve_gym.eval.config import EvalConfig, VerifierBackendConfig
    from eve_gym.eval.evaluate import run_eval
    from eve_gym.eval.presets import ARMS
    from eve_gym.runs import RunDirectory, record_key

    server = _Quiet(replies=MIXED, cycle=True, hang_s=5.0).start()
    verifier = VerifierBackendConfig(
        backend="vlm",
        vlm_base_url=(server.base_url,),
        vlm_model=server.model,
        vlm_timeout_s=1.0,
        image_size=112,
        sensor_size=64,
    )
    cfg = EvalConfig(
        tasks=("PickCube-v1",),
        arms=(ARMS["always"],),
        episodes=episodes,
        num_candidates=4,
        workers=workers,
        max_episode_steps=max_episode_steps,
        verifier=verifier,
        out=out,
        episode_timeout_s=episode_timeout_s,
        max_consecutive_errors=max(10, episodes),
        reconfigure=False,  # NOTE: a soak measures the machinery, not success rates: a cheap reset
    )
    monitor = Monitor(Path(out) / "episodes.jsonl", sample_every=sample_every, kill_every=kill_every)
    t0 = time.perf_counter()
    monitor.start()
    try:
        run_eval(cfg, argv=["benchmarks/soak.py"], progress=False)
    finally:
        monitor.stop.set()
        monitor.join()
        server.close()
    wall = time.perf_counter() - t0
    recs = RunDirectory(out).read_records()
    keys = [record_key(r) for r in recs]
    errors = [r["error"] for r in recs if r["error"]]
    faults: dict[str, int] = {}
    for r in recs:
        for k, v in (r.get("faults") or {}).items():
            faults[k] = faults.get(k, 0) + v
    return {
        "episodes": episodes,
        "records": len(recs),
        "unique_keys": len(set(keys)),
        "records_equal_episodes": len(recs) == episodes == len(set(keys)),
        "kills": monitor.kills,
        "error_records": len(errors),
        "errors_from_kills": sum("killed by SIGKILL" in e for e in errors),
        "other_errors": sorted({e.splitlines()[0] for e in errors if "killed by SIGKILL" not in e})[:5],
        "vlm_requests": type(server).count,
        "faults": faults,
        "growth": _growth(monitor.samples, warmup),
        "wall_s": round(wall, 1),
        "s_per_episode": round(wall / episodes, 3),
        "samples": monitor.samples,
        "command": " ".join(["python", "benchmarks/soak.py", *sys.argv[1:]]),
        "machine": machine(),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--kill-every", type=int, default=100, help="SIGKILL a worker every this many records (0: never)")
    p.add_argument("--sample-every", type=int, default=50)
    p.add_argument("--warmup", type=int, default=100, help="growth is measured from this episode on")
    p.add_argument("--max-episode-steps", type=int, default=8)
    p.add_argument("--out", default="outputs/soak")
    p.add_argument("--json", default=None, help="also write the figures here")
    a = p.parse_args(argv)
    res = soak(
        episodes=a.episodes,
        out=a.out,
        workers=a.workers,
        kill_every=a.kill_every,
        sample_every=a.sample_every,
        warmup=a.warmup,
        max_episode_steps=a.max_episode_steps,
    )
    text = json.dumps({k: v for k, v in res.items() if k != "samples"}, indent=2)
    print(text)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2) + "\n")
    if not res["records_equal_episodes"]:
        raise SystemExit(f"soak: {res['records']} records ({res['unique_keys']} unique) for {res['episodes']} episodes")
    return res


if __name__ == "__main__":
    main()
