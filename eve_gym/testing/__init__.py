"""Fakes shared by tests and doctests (re-exports only; each fake lives in its own module).

The public names are imported when first used, so that a worker process that unpickles a light job of this
package (:func:`eve_gym.testing.faults.toy_job`, :class:`~eve_gym.testing.faults.HangAtStartUp`) imports no
torch: the pool's tests then bound a healthy worker's start by the spawn and a few modules, not by torch's
import (~2 s, more under load).
"""

from __future__ import annotations

import importlib

__all__ = ["FakeChunkEnv", "ScriptedPolicy", "Reply", "ScriptedVLMServer", "payload_from_schema"]

#: public name -> the module of this package that defines it
_HOMES = {
    "FakeChunkEnv": "fakes",
    "ScriptedPolicy": "fakes",
    "Reply": "vlm_server",
    "ScriptedVLMServer": "vlm_server",
    "payload_from_schema": "vlm_server",
}


def __getattr__(name: str):
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{home}"), name)


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
