"""Fakes shared by tests and doctests (re-exports only; each fake lives in its own module)."""

from __future__ import annotations

from eve_gym.testing.fakes import FakeChunkEnv, ScriptedPolicy
from eve_gym.testing.vlm_server import Reply, ScriptedVLMServer, payload_from_schema

__all__ = ["FakeChunkEnv", "ScriptedPolicy", "Reply", "ScriptedVLMServer", "payload_from_schema"]
