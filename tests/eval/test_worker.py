"""eve_gym.eval.worker's process set-up: the heap frozen for the run (ManiSkill's per-reset gc.collect)."""

from __future__ import annotations

import subprocess
import sys
import textwrap


def test_a_worker_freezes_the_heap_for_the_run_and_leaves_a_heap_someone_else_froze_alone():
    # a fresh interpreter: _init_worker sets torch's threads and logging, which the test process keeps
    code = textwrap.dedent("""
        import gc
        from eve_gym.eval.worker import _init_worker, close_runtimes
        assert gc.get_freeze_count() == 0
        _init_worker(None, 1)
        frozen = gc.get_freeze_count()
        assert frozen > 10_000, frozen  # the imported stack (torch, ManiSkill, eve_gym) is out of the scans
        garbage = []
        garbage.append(garbage)  # a cycle made after the freeze is still collected
        del garbage
        assert gc.collect() >= 1
        _init_worker(None, 1)  # a second set-up in one process freezes nothing more
        assert gc.get_freeze_count() == frozen
        close_runtimes()
        assert gc.get_freeze_count() == 0  # the end of the run gives the objects back to the collector
        gc.freeze()  # the host application froze its heap: the worker neither adds to it nor unfreezes it
        theirs = gc.get_freeze_count()
        _init_worker(None, 1)
        close_runtimes()
        assert gc.get_freeze_count() == theirs
        print("ok")
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]


def test_the_fork_servers_preload_names_modules_that_import():
    # multiprocessing's fork server skips a preload module that fails to import, silently: a misspelt name would
    # only make every worker import the stack again
    import importlib

    from eve_gym.eval.worker import PRELOAD

    assert PRELOAD[0] == "eve_gym.eval.worker"
    for name in PRELOAD:
        importlib.import_module(name)
