"""Zero-shot VLM verifiers: the protocol, the OpenAI-compatible client, Pivot and Primitive, the audit log.

A verifier turns one env's `VerifierInput` into a `VerifierOutput` (a reference chunk, or an
abstention). `PivotVerifier` is generator-conditioned (it picks one of the base policy's
candidates drawn on the image); `PrimitiveVerifier` is generator-agnostic (it picks a recovery
primitive). Both talk to vLLM through `VLMClient`; `eve_gym.ops.aggregation.aggregate` blends
their answers, and `AuditLog` records every call.
"""

from __future__ import annotations

from eve_gym.ops.selection import select_diverse
from eve_gym.verifiers.audit import AuditLog
from eve_gym.verifiers.base import Verifier, VerifierInput, VerifierOutput, abstain, verify
from eve_gym.verifiers.client import ChatResult, VLMClient, VLMRequestError
from eve_gym.verifiers.parsing import parse_json_reply, validate_choice
from eve_gym.verifiers.pivot import PivotVerifier, build_pivot_prompt, draw_paths, project_points, render_pivot_image
from eve_gym.verifiers.primitive import PRIMITIVES, PrimitiveVerifier, primitive_displacement

__all__ = [
    "PRIMITIVES",
    "AuditLog",
    "ChatResult",
    "PivotVerifier",
    "PrimitiveVerifier",
    "VLMClient",
    "VLMRequestError",
    "Verifier",
    "VerifierInput",
    "VerifierOutput",
    "abstain",
    "build_pivot_prompt",
    "draw_paths",
    "parse_json_reply",
    "primitive_displacement",
    "project_points",
    "render_pivot_image",
    "select_diverse",
    "validate_choice",
    "verify",
]
