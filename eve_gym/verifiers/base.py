"""The verifier protocol: what a verifier reads (`VerifierInput`) and answers (`VerifierOutput`).

A verifier looks at one env's current observation (and, if generator-conditioned, the K candidate
chunks of the frozen policy) and answers with one reference trajectory, or abstains. Verifiers
never raise for server or parse problems: a timeout, an HTTP error, a refused connection, an
unparsable reply or an invalid choice all come back as an abstaining `VerifierOutput` whose
`parse_status` and `error` say what happened, so the ensemble can count the fallback.

Example:
    >>> import numpy as np
    >>> out = abstain("pivot", "error", error="timeout after 60.0 s")
    >>> out.abstained, out.choice, out.choice_label, out.parse_status
    (True, -1, 'none', 'error')
    >>> VerifierOutput("pivot", np.zeros((4, 7), np.float32), choice=3).abstained
    False

Change logs:
    0.1.0: first version.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from eve_gym.verifiers.client import VLMRequestError
from eve_gym.verifiers.parsing import parse_json_reply

__all__ = [
    "CONTEXT_SUFFIX",
    "aclose_clients",
    "Exchange",
    "ParseStatus",
    "PrimitiveMapper",
    "Verifier",
    "VerifierInput",
    "VerifierOutput",
    "abstain",
    "ask_json",
    "needs_images",
    "verify",
]

logger = logging.getLogger(__name__)

ParseStatus = Literal["ok", "repaired", "failed", "abstain", "error"]
"""How a verifier call ended: "ok" (the reply parsed as JSON without repair), "repaired" (parsed
after `json_repair`), "failed" (no JSON object, a missing key or an invalid choice), "abstain"
(the VLM chose "none"), "error" (no reply: timeout, HTTP error, refused connection)."""

PrimitiveMapper = Callable[[np.ndarray, "float | None", int], "tuple[np.ndarray, np.ndarray]"]
"""(displacement_world (3,) metres, gripper_cmd or None, horizon H) -> (trajectory (H, A) float32,
mask (H, A) bool): turns a primitive into a chunk in the env's action units."""

CONTEXT_SUFFIX = ":context"
"""``inp.images[camera + CONTEXT_SUFFIX]``, when present, is the camera framed on the gripper's
reach and the named objects (:mod:`eve_gym.verifiers.inputs`); the Primitive verifier draws on it and
defines its directions in it."""


@dataclass
class VerifierInput:
    """Everything a verifier may look at for one env at one replan step.

    Attributes:
        instruction: the task in natural language.
        images: camera name -> (H, W, 3) uint8 RGB image.
        camera_params: camera name -> {"intrinsic_cv": (3, 3), "extrinsic_cv": (3, 4)} float,
            OpenCV convention, extrinsic maps world to camera (ManiSkill's `sensor_param`).
        tcp_pose: (7,) float, world-frame TCP pose [x, y, z, qw, qx, qy, qz].
        control_mode: the env's controller, e.g. "pd_ee_delta_pos", "pd_joint_delta_pos".
        action_low: (A,) float lower bounds of the action space.
        action_high: (A,) float upper bounds of the action space.
        candidates: (K, H, A) float32 candidate chunks in env action units, or None.
        paths: (K, P, 3) float32 world-frame TCP positions decoded from `candidates`; row 0 of
            every path is the current TCP position. None when not decoded.
        gripper_index: action dim of the gripper (absolute command, +1 open / -1 closed), or None.
        goal_pos: (3,) float world-frame goal position for goal marking, or None.
        primitive_mapper: turns (displacement, gripper_cmd, H) into (trajectory, mask); see
            `PrimitiveMapper`. None when the env offers none.
        state: privileged simulator state. ONLY the oracle verifier may read it.
        history: past frames, oldest first, each camera name -> (H, W, 3) uint8 image.
        depth: camera name -> (H, W) float32 camera depth in metres of `images[camera]` (inf where
            nothing was rendered), for the legibility occlusion test; empty when not rendered.
        landmarks: the objects and goal the instruction names, name -> {"pos": (3,) world,
            "radius": m, "kind": "object" | "goal", "drawn": bool (the image must draw it: the
            scene hides it from cameras)}. Used to draw hidden goals and to measure whether every
            named thing is in the frame; never to decide.
        meta: bookkeeping copied into the audit log: env_idx, episode_id, step, task, and
            optionally chunk_size (the horizon H when `candidates` is None).

    Example:
        >>> import numpy as np
        >>> cam = {"intrinsic_cv": np.eye(3), "extrinsic_cv": np.eye(3, 4)}
        >>> inp = VerifierInput("pick the cube", {"base_camera": np.zeros((8, 8, 3), np.uint8)},
        ...                     {"base_camera": cam}, np.r_[0, 0, 0, 1, 0, 0, 0], "pd_ee_delta_pos",
        ...                     -np.ones(4), np.ones(4), meta={"chunk_size": 16})
        >>> inp.candidates is None, inp.gripper_index
        (True, -1)

    Change logs:
        0.1.0: first version.
    """

    instruction: str
    images: dict[str, np.ndarray]
    camera_params: dict[str, dict[str, np.ndarray]]
    tcp_pose: np.ndarray
    control_mode: str
    action_low: np.ndarray
    action_high: np.ndarray
    candidates: np.ndarray | None = None
    paths: np.ndarray | None = None
    gripper_index: int | None = -1
    goal_pos: np.ndarray | None = None
    primitive_mapper: PrimitiveMapper | None = None
    state: dict[str, Any] = field(default_factory=dict)
    history: list[dict[str, np.ndarray]] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
    depth: dict[str, np.ndarray] = field(default_factory=dict)
    landmarks: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass
class VerifierOutput:
    """One verifier's answer for one env.

    Attributes:
        verifier: the verifier's name ("pivot", "primitive", "oracle-pivot", ...); the ensemble
            looks its weight up under this name.
        trajectory: (H, A) float32 reference chunk in env action units; None = abstain.
        mask: (H, A) bool, the entries `trajectory` defines; None = all of them.
        choice: candidate index (into the K candidates) or primitive index; -1 = abstain.
        choice_label: the colour, the primitive name, or "none".
        reasoning: the VLM's rationale, "" if none.
        raw_reply: the VLM's reply text as received.
        parse_status: see `ParseStatus`.
        latency_s: wall time of the whole `averify` call, seconds.
        endpoint: base URL that answered the last attempt, None if no request was made.
        error: what went wrong, None on success and on a deliberate "none".
        prompt: the prompt text as sent.
        image_sent: (H, W, 3) uint8, the current image with overlays, before client resizing.
        legibility: what the image carries (`eve_gym.ops.legibility.legibility`: path lengths and
            separations in pixels, visible fractions, named objects in frame), None if not measured.

    Example:
        >>> import numpy as np
        >>> VerifierOutput("primitive", np.zeros((2, 4), np.float32), choice=0).abstained
        False

    Change logs:
        0.1.0: first version.
    """

    verifier: str
    trajectory: np.ndarray | None
    mask: np.ndarray | None = None
    choice: int = -1
    choice_label: str = "none"
    reasoning: str = ""
    raw_reply: str = ""
    parse_status: ParseStatus = "ok"
    latency_s: float = 0.0
    endpoint: str | None = None
    error: str | None = None
    prompt: str | None = None
    image_sent: np.ndarray | None = None
    legibility: dict[str, Any] | None = None

    @property
    def abstained(self) -> bool:
        """True when the verifier gave no trajectory (a "none" choice or any failure)."""
        return self.trajectory is None or self.choice < 0


@runtime_checkable
class Verifier(Protocol):
    """A verifier: `name`, `uses_candidates`, and `averify(inp) -> VerifierOutput`.

    `uses_candidates` is True for generator-conditioned verifiers (they choose among the base
    policy's candidates) and False for generator-agnostic ones (they propose their own motion).
    An optional `uses_images` (default True) says whether the verifier reads `inp.images` / `inp.depth`;
    a stack whose verifiers all say False renders none (:func:`needs_images`).

    Example:
        >>> from eve_gym.verifiers.pivot import PivotVerifier
        >>> isinstance(PivotVerifier(client=None), Verifier)
        True

    Change logs:
        0.1.0: first version.
    """

    name: str
    uses_candidates: bool

    async def averify(self, inp: VerifierInput) -> VerifierOutput:
        """Answer for one env; never raises for server or parse problems."""
        ...


def needs_images(verifiers) -> bool:
    """Whether any of ``verifiers`` reads the input's images: its ``uses_images``, True when it has none.

    Example:
        >>> from eve_gym.verifiers.oracle import OracleVerifier
        >>> from eve_gym.verifiers.pivot import PivotVerifier
        >>> oracle = OracleVerifier("pivot", target_fn=lambda s: None)
        >>> needs_images([oracle]), needs_images([oracle, PivotVerifier(client=None)]), needs_images([object()])
        (False, True, True)
    """
    return any(getattr(v, "uses_images", True) for v in verifiers)


def abstain(
    verifier: str, parse_status: ParseStatus, *, error: str | None = None, **fields: Any
) -> VerifierOutput:
    """Build an abstaining output and log why (warning for failures, debug for a "none" choice).

    Args:
        verifier: the verifier's name.
        parse_status: "abstain" for a deliberate "none", else "failed" or "error".
        error: what went wrong (required in spirit for "failed"/"error").
        **fields: further `VerifierOutput` fields (raw_reply, prompt, latency_s, ...).
    """
    if parse_status in ("failed", "error"):
        logger.warning("verifier %s abstains (%s): %s", verifier, parse_status, error)
    else:
        logger.debug("verifier %s abstains (%s)", verifier, parse_status)
    return VerifierOutput(
        verifier, None, choice=-1, choice_label="none", parse_status=parse_status, error=error, **fields
    )


@dataclass
class Exchange:
    """One prompt/reply round trip: the parsed reply, or the abstention that ends the call.

    Attributes:
        data: the reply's JSON object, None when the call already failed.
        status: "ok" or "repaired" (how `data` was parsed); the failure's status otherwise.
        fields: `VerifierOutput` fields to pass on: prompt, image_sent, raw_reply, endpoint,
            reasoning.
        failure: the abstaining output to return when `data` is None.
    """

    data: dict[str, Any] | None
    status: ParseStatus
    fields: dict[str, Any]
    failure: VerifierOutput | None = None


async def ask_json(
    verifier: str,
    client: Any,
    prompt: str,
    images: list[np.ndarray],
    schema: dict[str, Any],
    *,
    image_sent: np.ndarray,
) -> Exchange:
    """Send the prompt, parse the JSON reply; server errors and unparsable replies become abstentions."""
    fields: dict[str, Any] = {"prompt": prompt, "image_sent": image_sent}
    try:
        result = await client.achat(prompt, images, schema)
    except VLMRequestError as err:
        return Exchange(
            None, "error", fields, abstain(verifier, "error", error=str(err), endpoint=err.endpoint, **fields)
        )
    fields.update(raw_reply=result.text, endpoint=result.endpoint)
    data, status = parse_json_reply(result.text)
    if data is None:
        return Exchange(
            None, "failed", fields, abstain(verifier, "failed", error="no JSON object in the reply", **fields)
        )
    fields["reasoning"] = str(data.get("reasoning", ""))
    return Exchange(data, status, fields)


async def aclose_clients(verifiers) -> None:
    """Closes the ``client`` of each verifier that has one with ``aclose`` (VLM clients hold
    connections bound to the running event loop; call this before the loop ends)."""
    for v in verifiers:
        client = getattr(v, "client", None)
        if client is not None and hasattr(client, "aclose"):
            await client.aclose()


async def timed(call: Awaitable[VerifierOutput]) -> VerifierOutput:
    """Awaits one verifier call and stores its wall time in ``latency_s`` (every verifier's `averify`)."""
    start = time.perf_counter()
    out = await call
    out.latency_s = time.perf_counter() - start
    return out


def verify(verifier: Verifier, inp: VerifierInput) -> VerifierOutput:
    """Run `verifier.averify(inp)` to completion in a fresh event loop (sync callers, scripts).

    The verifier's `client` (if it has one with `aclose`) is closed before the loop ends, so no
    connection outlives it. When called from a thread that already runs a loop (a notebook), the
    call runs in a worker thread with its own loop.
    """

    async def _run() -> VerifierOutput:
        try:
            return await verifier.averify(inp)
        finally:
            await aclose_clients([verifier])

    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(_run())
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
        return pool.submit(asyncio.run, _run()).result()
