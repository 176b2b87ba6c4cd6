"""Removes each reliability protection in a scratch copy of the tree and runs the test that holds it: it must fail.

Each entry of :data:`MUTATIONS` names one protection of the README's reliability table (issue 36), the
source edit that removes it (one exact string replaced, found exactly once) and the test(s) that must
then fail. The working tree is copied to a scratch folder once; each mutation is applied to that copy,
its tests run there (``PYTHONPATH`` = the copy), and the file is restored before the next. The checkout
itself is never edited. A mutation whose tests still pass is a test that does not hold its protection
(exit 1).

    python scripts/check_protections.py --list
    python scripts/check_protections.py                  # the ones marked cheap (a few minutes on 2 cores)
    python scripts/check_protections.py --all            # also the sim / Ray / soak ones (tens of minutes)
    python scripts/check_protections.py --only pool_death lock_off

Results go to stdout as a markdown table (protection, mutation, test, result, wall s).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    id: str
    protection: str
    file: str
    old: str
    new: str
    tests: tuple[str, ...]
    cheap: bool = True
    timeout_s: int = 300  # pytest-timeout per test: a removed limit turns a hang into this timeout


HANG_POOL = "tests/eval/test_pool.py"
MUTATIONS: tuple[Mutation, ...] = (
    Mutation(
        "lock_off",
        "one writer per run folder",
        "eve_gym/runs.py",
        "            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)\n",
        "            pass\n",
        ("tests/eval/test_run_lock.py",),
    ),
    Mutation(
        "stale_lock_refused",
        "a killed run's lock is taken over",
        "eve_gym/runs.py",
        "        if previous:\n",
        "        if previous:\n            os.close(fd)\n            raise RunLocked(f'held by {previous}', None)\n",
        ("tests/eval/test_run_lock.py::test_a_live_holder_is_named_and_a_killed_ones_lock_is_taken_over",),
    ),
    Mutation(
        "half_line_kept",
        "full disk: no half record line",
        "eve_gym/runs.py",
        "                os.ftruncate(fd, start)  # NOTE: shrinking needs no free space\n",
        "                pass\n",
        ("tests/eval/test_full_disk.py::test_a_line_cut_by_a_full_disk_is_removed_and_one_line_raised",),
    ),
    Mutation(
        "enospc_not_diskfull",
        "full disk: one line naming the file (DiskFull), not an OSError",
        "eve_gym/runs.py",
        "            if is_disk_full(exc):\n                raise _disk_full(path, exc) from None\n            raise\n",
        "            raise\n",
        (
            "tests/eval/test_full_disk.py::test_a_line_cut_by_a_full_disk_is_removed_and_one_line_raised",
            "tests/eval/test_full_disk.py::test_an_audit_line_on_a_full_disk_raises_and_leaves_no_half_line",
        ),
    ),
    Mutation(
        "write_not_atomic",
        "full disk: manifest / summary / videos replaced atomically",
        "eve_gym/runs.py",
        "    path = Path(path)\n    fd, tmp = tempfile.mkstemp(",
        "    path = Path(path)\n    path.write_bytes(data)\n    return\n    fd, tmp = tempfile.mkstemp(",
        ("tests/eval/test_full_disk.py::test_an_atomic_write_on_a_full_disk_leaves_the_old_file_and_no_temp",),
    ),
    Mutation(
        "video_dropped",
        "full disk: a video is not dropped silently",
        "eve_gym/eval/runner.py",
        "    except DiskFull:\n        raise\n    except Exception as e:  # noqa: BLE001 - a video is a by-product",
        "    except DiskFull:\n        return\n    except Exception as e:  # noqa: BLE001 - a video is a by-product",
        ("tests/eval/test_full_disk.py::test_a_video_or_audit_image_on_a_full_disk_raises_instead_of_being_dropped",),
    ),
    Mutation(
        "diskfull_as_error_record",
        "full disk inside an episode stops the run (no error record)",
        "eve_gym/eval/runner.py",
        "        if isinstance(e, DiskFull) or is_disk_full(e):  # a full disk",
        "        if False:  # a full disk",
        ("tests/eval/test_full_disk.py::test_a_full_disk_inside_an_episode_stops_the_run_instead_of_an_error_record",),
    ),
    Mutation(
        "pool_death_unseen",
        "a worker that dies (SIGSEGV / SIGKILL): its episode is an error record naming the signal",
        "eve_gym/eval/pool.py",
        "        if not w.proc.is_alive():\n            w.proc.join()\n",
        "        if False:\n            w.proc.join()\n",
        (HANG_POOL + "::test_a_worker_that_dies_or_hangs_costs_its_job_and_is_replaced",),
    ),
    Mutation(
        "pool_no_timeout",
        "a worker that hangs in an episode past --episode-timeout-s is killed",
        "eve_gym/eval/pool.py",
        "        if self.timeout_s is not None and w.since is not None and time.monotonic() - w.since > self.timeout_s",
        "        if False:",
        (HANG_POOL + "::test_a_worker_that_dies_or_hangs_costs_its_job_and_is_replaced",),
        timeout_s=120,
    ),
    Mutation(
        "pool_no_startup_limit",
        "a worker that hangs at start-up (imports, initializer) is killed and replaced",
        "eve_gym/eval/pool.py",
        "                elif self._startup_overdue(w):",
        "                elif False:",
        (
            HANG_POOL + "::test_a_worker_that_hangs_at_start_up_is_replaced_and_the_run_goes_on",
            HANG_POOL + "::test_workers_that_never_start_stop_the_run_in_one_line",
        ),
        timeout_s=240,
    ),
    Mutation(
        "eval_workers2_no_startup_limit",
        "--workers 2: workers that never start stop eve-eval's run in one line",
        "eve_gym/eval/pool.py",
        "                elif self._startup_overdue(w):",
        "                elif False:",
        ("tests/eval/test_worker_death.py::test_workers_2_workers_that_never_start_stop_the_run_in_one_line",),
        cheap=False,
        timeout_s=300,
    ),
    Mutation(
        "eval_workers2_death_unseen",
        "--workers 2: a worker killed in an episode (real eve-eval run)",
        "eve_gym/eval/pool.py",
        "        if not w.proc.is_alive():\n            w.proc.join()\n",
        "        if False:\n            w.proc.join()\n",
        (
            "tests/eval/test_worker_death.py::test_workers_2_a_dead_or_hung_worker_is_an_error_record_and_the_run_goes_on",
        ),
        cheap=False,
        timeout_s=900,
    ),
    Mutation(
        "ray_actor_not_replaced",
        "Ray: a lost actor is replaced and its episode retried, then recorded",
        "eve_gym/eval/ray_executor.py",
        "            except RayActorError as e:\n",
        "            except RayActorError as e:\n                raise\n",
        ("tests/eval/test_worker_death.py::test_ray_a_dead_or_hung_actor_is_an_error_record_and_the_run_goes_on",),
        cheap=False,
        timeout_s=900,
    ),
    Mutation(
        "ray_no_timeout",
        "Ray: an actor hung past --episode-timeout-s is killed, its episode recorded",
        "eve_gym/eval/ray_executor.py",
        "        ref = next((r for r in running if now - since[r] > limit), None) if limit is not None else None\n",
        "        ref = None\n",
        ("tests/eval/test_worker_death.py::test_ray_a_dead_or_hung_actor_is_an_error_record_and_the_run_goes_on",),
        cheap=False,
        timeout_s=900,
    ),
    Mutation(
        "ray_no_startup_limit",
        "Ray: an actor that hangs at start-up is replaced; actors that never start stop the run in one line",
        "eve_gym/eval/ray_executor.py",
        "            ready, _ = ray.wait(refs, num_returns=len(refs), timeout=startup_s)\n",
        "            ready, _ = ray.wait(refs, num_returns=len(refs))\n",
        (
            "tests/eval/test_worker_death.py::test_ray_actors_that_hang_at_start_up_are_replaced_then_stop_the_run_in_one_line",
        ),
        cheap=False,
        timeout_s=300,
    ),
    Mutation(
        "hostile_undecodable_unwrapped",
        "hostile client: malformed / truncated msgpack gets one error line",
        "eve_gym/policies/serve.py",
        '                raise RequestError(f"undecodable msgpack request: {type(e).__name__}: {e}") from None\n',
        "                raise\n",
        (
            "tests/policies/test_remote_hostile.py::test_a_bad_frame_gets_one_error_line_and_the_connection_keeps_serving",
        ),
    ),
    Mutation(
        "hostile_traceback_sent",
        "hostile client: no traceback sent to the client",
        "eve_gym/policies/serve.py",
        '            first = (str(e).strip().splitlines() or [""])[0][:500]\n',
        "            first = str(e)\n",
        ("tests/policies/test_remote_hostile.py::test_a_failing_policy_sends_no_traceback",),
    ),
    Mutation(
        "hostile_object_dtype",
        "hostile client: object / void / complex dtypes refused by the decoder",
        "eve_gym/policies/wire.py",
        '    if dtype.kind in ("V", "O", "c"):  # an object array',
        "    if False:  # an object array",
        (
            "tests/policies/test_remote_hostile.py::test_a_bad_frame_gets_one_error_line_and_the_connection_keeps_serving",
        ),
    ),
    Mutation(
        "hostile_shape_unchecked",
        "hostile client: wrong shapes and dtypes get one error line",
        "eve_gym/policies/serve.py",
        "    if x.ndim not in ndim:\n",
        "    if False:\n",
        (
            "tests/policies/test_remote_hostile.py::test_a_bad_frame_gets_one_error_line_and_the_connection_keeps_serving",
        ),
    ),
    Mutation(
        "hostile_unknown_method",
        "hostile client: an unknown method gets one error line",
        "eve_gym/policies/serve.py",
        '        if method not in (None, "sample", "guided_sample"):\n',
        "        if False:\n",
        (
            "tests/policies/test_remote_hostile.py::test_a_bad_frame_gets_one_error_line_and_the_connection_keeps_serving",
        ),
    ),
    Mutation(
        "hostile_k_unbounded",
        "hostile client: K above 1024 refused (bounded memory)",
        "eve_gym/policies/serve.py",
        "            if k > MAX_NUM_SAMPLES:\n",
        "            if False:\n",
        (
            "tests/policies/test_remote_hostile.py::test_a_bad_frame_gets_one_error_line_and_the_connection_keeps_serving",
        ),
    ),
    Mutation(
        "hostile_frames_unbounded",
        "hostile client: an oversized frame closes that connection only (bounded memory)",
        "eve_gym/policies/serve.py",
        "max_size=self.max_frame_bytes,",
        "max_size=None,",
        ("tests/policies/test_remote_hostile.py::test_an_oversized_frame_closes_only_that_connection",),
    ),
    Mutation(
        "hostile_serial_server",
        "hostile client: 32 clients at once and one that never speaks are all served",
        "eve_gym/policies/serve.py",
        "        self.num_connections += 1\n",
        "        while self.num_connections > 0:  # one client at a time\n            await asyncio.sleep(0.01)\n"
        "        self.num_connections += 1\n",
        ("tests/policies/test_remote_hostile.py::test_32_clients_at_once_and_one_that_never_speaks_are_all_served",),
        timeout_s=400,
    ),
    Mutation(
        "hostile_connections_unbounded",
        "hostile client: past --max-connections a client gets HTTP 503",
        "eve_gym/policies/serve.py",
        "        if self.num_connections >= self.max_connections:\n",
        "        if False:\n",
        ("tests/policies/test_remote_hostile.py::test_past_max_connections_a_client_is_refused_not_queued",),
    ),
    Mutation(
        "token_not_required_off_loopback",
        "a token is required to bind off loopback",
        "eve_gym/policies/serve.py",
        "        if not is_loopback(host) and not token:\n",
        "        if False:\n",
        ("tests/policies/test_remote_hostile.py::test_a_token_is_required_off_loopback_and_checked_in_openpis_header",),
    ),
    Mutation(
        "token_not_checked",
        "the token is checked (HTTP 401 without it)",
        "eve_gym/policies/serve.py",
        "        if self.token is not None:\n            got = request.headers",
        "        if False:\n            got = request.headers",
        ("tests/policies/test_remote_hostile.py::test_a_token_is_required_off_loopback_and_checked_in_openpis_header",),
    ),
    Mutation(
        "policy_task_fit_unchecked",
        "a pixel policy on a state task is refused before any env",
        "eve_gym/eval/preflight.py",
        '    layout = getattr(policy, "layout", None)\n    if not isinstance(layout, PixelLayout):\n',
        '    layout = getattr(policy, "layout", None)\n    if True:\n',
        ("tests/eval/test_policy_task_fit.py",),
    ),
    Mutation(
        "sha_unverified",
        "checkpoint integrity: changed weights are refused",
        "eve_gym/policies/cards.py",
        "        if not accept_modified:\n            raise CheckpointError(msg)\n",
        "        if False:\n            raise CheckpointError(msg)\n",
        ("tests/policies/test_weights_sha256.py",),
    ),
    Mutation(
        "sha_not_called",
        "checkpoint integrity: every loader (SB3 too) verifies the weights",
        "eve_gym/policies/factory.py",
        "    verify_weights(path, accept_modified=accept_modified_weights)",
        "    pass",
        ("tests/policies/test_weights_sha256.py",),
    ),
    Mutation(
        "soak_death_unseen",
        "soak: one record per episode through worker kills",
        "eve_gym/eval/pool.py",
        "        if not w.proc.is_alive():\n            w.proc.join()\n",
        "        if False:\n            w.proc.join()\n",
        ("tests/eval/test_soak.py",),
        cheap=False,
        timeout_s=900,
    ),
)


def _copy_tree(dest: Path) -> None:
    ignore = shutil.ignore_patterns(
        ".git", "__pycache__", ".pytest_cache", ".ruff_cache", "outputs", "runs", ".venv", "*.egg-info"
    )
    shutil.copytree(ROOT, dest, ignore=ignore, dirs_exist_ok=True)


def run(m: Mutation, scratch: Path, python: str) -> tuple[str, float]:
    """Applies ``m`` in ``scratch``, runs its tests, restores the file; returns (result, wall s)."""
    target = scratch / m.file
    original = target.read_text()  # the snapshot copied at the start
    found = original.count(m.old)
    if found != 1:
        return f"MUTATION STALE: the string is found {found} times in {m.file}", 0.0
    target.write_text(original.replace(m.old, m.new))
    env = {**os.environ, "PYTHONPATH": str(scratch)}
    cmd = [python, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", f"--timeout={m.timeout_s}", *m.tests]
    t0 = time.monotonic()
    # a module's own timeout mark wins over --timeout: the whole run is bounded too (collection included), and
    # stopped with its workers (its own process group)
    proc = subprocess.Popen(
        cmd, cwd=scratch, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        stdout, stderr = proc.communicate(timeout=m.timeout_s + 600)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return f"fails (hangs: no result after {m.timeout_s + 600} s, stopped)", time.monotonic() - t0
    finally:
        target.write_text(original)
    wall = time.monotonic() - t0
    tail = [line for line in stdout.strip().splitlines() if line.strip()][-1:] or [""]
    if proc.returncode == 0:
        return f"NOT CAUGHT: tests pass without the protection ({tail[0]})", wall
    if proc.returncode in (4, 5):  # usage error / no tests collected: not a verdict
        return f"TEST NOT RUN (pytest exit {proc.returncode}: {tail[0]})", wall
    why = "timeout" if "Timeout" in stdout or "Timeout" in stderr else "failed"
    return f"fails ({why}: {tail[0]})", wall


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="+", metavar="ID", help="these mutations only")
    p.add_argument("--all", action="store_true", help="also the sim, Ray and soak mutations (slow)")
    p.add_argument("--list", action="store_true", help="list the mutations and exit")
    p.add_argument("--scratch", help="scratch folder (default: a new temporary one, removed at the end)")
    args = p.parse_args(argv)
    chosen = [m for m in MUTATIONS if (m.id in args.only if args.only else (args.all or m.cheap))]
    if args.only and len(chosen) != len(set(args.only)):
        p.error(f"unknown ids {sorted(set(args.only) - {m.id for m in MUTATIONS})}")
    if args.list:
        for m in MUTATIONS:
            print(f"{m.id:34s} {'cheap' if m.cheap else 'slow '}  {m.protection}")
        return 0
    scratch = Path(args.scratch) if args.scratch else Path(tempfile.mkdtemp(prefix="eve-protections-"))
    _copy_tree(scratch)
    bad = 0
    print("| protection | mutation (file) | test | without the protection | wall s |")
    print("|---|---|---|---|---|")
    try:
        for m in chosen:
            result, wall = run(m, scratch, sys.executable)
            bad += not result.startswith("fails")
            tests = ", ".join(f"`{t.removeprefix('tests/')}`" for t in m.tests)
            print(f"| {m.protection} | `{m.id}` ({m.file}) | {tests} | {result} | {wall:.0f} |", flush=True)
    finally:
        if not args.scratch:
            shutil.rmtree(scratch, ignore_errors=True)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
