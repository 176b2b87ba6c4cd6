"""Replays `make test`'s pytest-xdist scheduling (`--dist loadgroup`) with each test's time from a junit xml.

    python benchmarks/xdist_schedule.py JUNIT.xml [--workers 2]

collects the suite in this process (the tree's own conftest.py, so its xdist groups) and hands the tests out as
pytest-xdist 3.9's LoadGroupScheduling does: one scope per xdist_group, one per other test, the scopes ordered by
their number of tests (``--loadscope-reorder``, the default), a worker given the next scope when 2 or fewer of its
tests are left. It prints each worker's busy time and the idle tail (the time one worker waits for the other at
the end). The junit's times are those of the run that wrote it (setup and teardown included), not of this tree's
changes; the workers' start and the collection are not in them. benchmarks/README.md ("Test time") quotes it.
"""

from __future__ import annotations

import argparse
import collections
import re
import xml.etree.ElementTree as ET

import pytest


def junit_times(path: str) -> dict[tuple[str, str], float]:
    """``(classname, name) -> seconds`` of every testcase."""
    root = ET.parse(path).getroot()
    return {(tc.get("classname"), tc.get("name")): float(tc.get("time") or 0) for tc in root.iter("testcase")}


def junit_key(nodeid: str) -> tuple[str, str]:
    """The (classname, name) pytest's junit writes for ``nodeid``."""
    path, bracket, params = nodeid.partition("[")
    names = path.split("::")
    names[0] = re.sub(r"\.py$", "", names[0].replace("/", "."))
    names[-1] += bracket + params
    return ".".join(names[:-1]), names[-1]


class _Items:
    def __init__(self) -> None:
        self.items: list[tuple[str, str | None]] = []

    def pytest_collection_finish(self, session: pytest.Session) -> None:
        for item in session.items:
            names = {
                str(m.args[0] if m.args else m.kwargs.get("name", "default")) for m in item.iter_markers("xdist_group")
            }
            self.items.append((item.nodeid, "_".join(sorted(names)) if names else None))


def replay(durations: list[tuple[str | None, float]], workers: int) -> tuple[list[float], list[float]]:
    """(each worker's end, each worker's busy time) of ``(group, seconds)`` in collection order."""
    scopes: dict[object, list[float]] = collections.OrderedDict()
    for i, (group, t) in enumerate(durations):
        scopes.setdefault(group if group is not None else i, []).append(t)
    units = [ts for _, ts in sorted(scopes.items(), key=lambda kv: -len(kv[1]))]  # a stable sort
    queued = [collections.deque() for _ in range(workers)]
    clock, busy = [0.0] * workers, [0.0] * workers
    for n in list(range(workers)) * 2:  # each worker starts with two scopes where it can
        if units and (not queued[n] or len(queued[n]) <= 2):
            queued[n].extend(units.pop(0))
    while any(queued):
        n = min((i for i in range(workers) if queued[i]), key=lambda i: clock[i] + queued[i][0])
        t = queued[n].popleft()
        clock[n] += t
        busy[n] += t
        if units and len(queued[n]) <= 2:
            queued[n].extend(units.pop(0))
        for i in range(workers):  # an idle worker takes the next scope now
            if not queued[i] and units:
                clock[i] = max(clock[i], clock[n])
                queued[i].extend(units.pop(0))
    return clock, busy


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("junit")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    times = junit_times(args.junit)
    plugin = _Items()
    pytest.main(["--collect-only", "-q", "-p", "no:cacheprovider"], plugins=[plugin])
    missing = [nodeid for nodeid, _ in plugin.items if junit_key(nodeid) not in times]
    ends, busy = replay([(g, times.get(junit_key(nodeid), 0.0)) for nodeid, g in plugin.items], args.workers)
    print(
        f"{len(plugin.items)} tests ({len(missing)} without a junit time), {args.workers} workers: "
        f"wall {max(ends):.0f} s, busy {' / '.join(f'{b:.0f}' for b in busy)} s (sum {sum(busy):.0f} s), "
        f"idle tail {max(ends) - min(ends):.0f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
