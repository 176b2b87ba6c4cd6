"""Pinned CPU numerics: one level of torch CPU kernels (AVX2) on every x86 machine, whatever its own CPU offers.

torch picks its CPU kernels per instruction set at run time: ATen's vectorised kernels (``ATEN_CPU_CAPABILITY``:
``default``, ``avx2``, ``avx512``), oneDNN's convolutions (``ONEDNN_MAX_CPU_ISA``) and MKL's GEMM (``MKL_CBWR``,
Intel's conditional numerical reproducibility). The Intel Xeon of the committed runs ran the AVX-512 kernels and
this project's AMD EPYC runs the AVX2 ones, and their float results differ in the last bits. A rollout is chaotic
enough that such bits change an episode's outcome: on this project's machines the base arm of PickCube-v1 seed 1001
(K = 8) ends ``too_slow_failure`` under AVX2 and ``cant_grasp_failure`` under ATen's ``default`` kernels or MKL's
``COMPATIBLE`` branch (measured; docs/claims.md). So every entry point pins the three to their AVX2 level, which
every x86 server CPU since 2013 (Intel Haswell, AMD Zen) has, before torch computes anything, so that both vendors
run the same AVX2 code paths (held on this AMD machine by forcing another capability in a subprocess,
tests/test_numerics.py; equality with an Intel machine under the pin is not yet measured: none was at hand). The
AVX2 level costs nothing here (40 candidates of the diffusion policy: 199 ms native, 188 ms pinned; the universal
``default`` / ``COMPATIBLE`` / ``SSE41`` level costs 2x).

The pin is applied when ``eve_gym`` is imported (``eve_gym/__init__.py`` calls :func:`pin_cpu_numerics` first), so
``eve-eval``, ``eve-train``, ``eve-serve-policy``, their worker processes (which inherit the environment), Ray
actors and the test session all run pinned. ``EVE_NATIVE_NUMERICS=1`` keeps the machine's own kernels (faster on an
AVX-512 CPU; records are then a property of that CPU). Each run's ``manifest.json`` records :func:`numerics_report`
under ``numerics``.

Threads are pinned elsewhere (``EvalConfig.torch_threads``, 1 by default): a GEMM's reduction order depends on them.
The simulator (PhysX on the CPU) has no such switch; committed Fetch and PickCube records made on an Intel Xeon
replay on an AMD EPYC (tests/test_claims.py), so its results hold across these CPUs.
"""

from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping
from typing import Any

__all__ = ["PINNED", "OPT_OUT", "pin_cpu_numerics", "numerics_report"]

#: the environment variables that choose torch's CPU kernels, and their pinned (AVX2) values
PINNED: dict[str, str] = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_CBWR": "AVX2"}
#: set to 1 to keep the machine's own kernels
OPT_OUT = "EVE_NATIVE_NUMERICS"


def pin_cpu_numerics(environ: MutableMapping[str, str] | None = None) -> bool:
    """Set :data:`PINNED` in ``environ`` (``os.environ``), overriding what is there, unless ``EVE_NATIVE_NUMERICS=1``.

    Child processes inherit ``os.environ``, so workers run pinned too. Returns whether the pin is in force.
    torch reads these variables lazily (at its first kernel dispatch), so the pin must run before torch computes
    anything; ``import eve_gym`` does it first.

    Example:
        >>> env = {"ATEN_CPU_CAPABILITY": "default"}
        >>> pin_cpu_numerics(env), env["ATEN_CPU_CAPABILITY"], env["MKL_CBWR"]
        (True, 'avx2', 'AVX2')
        >>> env = {"EVE_NATIVE_NUMERICS": "1"}
        >>> pin_cpu_numerics(env), "MKL_CBWR" in env
        (False, False)
    """
    environ = os.environ if environ is None else environ
    if environ.get(OPT_OUT, "").strip().lower() in ("1", "true", "yes"):
        return False
    environ.update(PINNED)
    return True


def _cpu_model() -> str | None:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def numerics_report() -> dict[str, Any]:
    """What chose this process's float results, for the run manifest.

    Keys: ``pinned`` (bool: every :data:`PINNED` variable has its pinned value), ``env`` (the three variables as
    set, and ``OPENBLAS_CORETYPE``, which numpy's BLAS reads), ``torch_cpu_capability`` (what ATen runs, e.g.
    ``AVX2``), ``cpu`` (the model name), ``torch_threads``.
    """
    keys = (*PINNED, "OPENBLAS_CORETYPE", OPT_OUT)
    report: dict[str, Any] = {
        "pinned": all(os.environ.get(k) == v for k, v in PINNED.items()),
        "env": {k: os.environ.get(k) for k in keys},
        "cpu": _cpu_model(),
    }
    torch = sys.modules.get("torch")
    if torch is not None:
        report["torch_cpu_capability"] = torch.backends.cpu.get_cpu_capability()
        report["torch_threads"] = torch.get_num_threads()
    return report
