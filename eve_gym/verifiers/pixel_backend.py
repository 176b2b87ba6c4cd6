"""The `pixel` verifier: an OpenAI-compatible server that answers Pivot and Primitive prompts from the image alone.

It is NOT a VLM and reads NO simulator state: it sees exactly what a VLM would see (the request's
images and text), through the same client, prompt, schema, parsing and audit path, so every VLM
arm can run offline end to end. It measures what the prompt images carry: a decision that needs
more than the pixels show cannot be made here either.

How it answers (`PixelPolicy`):

1. Decode the last image of the request (the current view) and read the options from the JSON
   schema in `response_format` (or, without one, from the prompt's lines).
2. Segment what the prompt says is drawn: each option's numbered end disc by its colour (Pivot:
   `PALETTE`; Primitive: `PRIMITIVE_MARKS`), the gripper's black dot, the goal marker or its
   border arrow (green), and the task's object by the colour word the instruction gives it
   ("red cube": red pixels; border arrows toward objects are red too).
3. Target: for pick-and-place instructions, a point above the object (image-up), until the
   gripper dot is over it; then the object; once the dot lies on the object, the goal. For push
   and pull instructions ("push the blue cube into the red and white target region"), the contact
   point on the object's far side from the goal, until the gripper dot is there; then the goal.
4. Pivot: the path whose end disc is nearest the target in the image. Primitive: "Gripper
   Close" when the gripper dot is on the object's centre; else the nudge whose disc is nearest
   the target, if it brings the gripper at least `min_gain_px` closer; else "none". Mobile-style
   prompts get all-null commands (abstain).

`PixelVerifierServer` runs it on loopback (`eve_gym.verifiers.loopback`, the scaffolding the scripted test server
shares);
``python -m eve_gym.verifiers.pixel_backend --port 0`` serves it until interrupted and prints its URL;
``eve-eval --verifiers pixel`` starts one per worker and points the VLM backend at it.

Example:
    >>> import numpy as np
    >>> img = np.full((64, 64, 3), 128, np.uint8)
    >>> img[10:20, 40:50] = (200, 20, 20)  # a red object
    >>> mask = colour_mask(img, "red")
    >>> [int(v) for v in blob_centre(mask)]
    [44, 14]

Change logs:
    0.1.0: first version.
    0.2.0: push and pull instructions (contact point behind the object, then the goal); a red and
        white target region as the goal; drawn marker colours kept out of the object's mask.
"""

from __future__ import annotations

import argparse
import base64
import json
import logging
import re
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from eve_gym.verifiers.loopback import LoopbackChatServer
from eve_gym.verifiers.pivot import GOAL_RGB, PALETTE, marker_radius
from eve_gym.verifiers.primitive import PRIMITIVE_MARKS, PRIMITIVES

__all__ = [
    "MODEL",
    "PixelPolicy",
    "PixelVerifierServer",
    "blob_centre",
    "colour_mask",
    "decode_request",
    "find_disc",
    "shared_server",
]

logger = logging.getLogger(__name__)

MODEL = "eve-pixel"
"""The model id the pixel server reports (and eve-eval sends)."""


def colour_mask(image: np.ndarray, colour: str | tuple[int, int, int], tol: int = 40) -> np.ndarray:
    """(H, W) bool: pixels of a colour word ("red", "green", "blue", "yellow") or near an RGB value.

    Words are broad hue tests for rendered objects (shaded); RGB tuples match drawn markers
    (every channel within `tol`).
    """
    img = image.astype(np.int32)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    if isinstance(colour, str):
        tests = {
            "red": (r > 90) & (r > 2 * g + 30) & (r > 2 * b + 30),
            "green": (g > 110) & (g > r + 60) & (g > b + 60),
            "blue": (b > 110) & (b > r + 60) & (b > g + 40),
            "yellow": (r > 170) & (g > 150) & (b < 90),
        }
        if colour not in tests:
            raise ValueError(f"`colour` word must be one of {sorted(tests)}, got {colour!r}")
        return tests[colour]
    ref = np.asarray(colour, np.int32)
    return (np.abs(img - ref) <= tol).all(axis=-1)


def blob_centre(mask: np.ndarray, min_area: int = 1) -> np.ndarray | None:
    """(u, v) centroid of the largest connected component of `mask` with at least `min_area` pixels."""
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    areas = stats[1:, cv2.CC_STAT_AREA]
    best = int(np.argmax(areas))
    if areas[best] < min_area:
        return None
    return centroids[1 + best]


def _blob_box(mask: np.ndarray) -> tuple[np.ndarray, float] | None:
    """(centre (2,), size px = sqrt(area)) of the largest component of `mask`."""
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return centroids[best], float(np.sqrt(stats[best, cv2.CC_STAT_AREA]))


def find_disc(image: np.ndarray, rgb: tuple[int, int, int], radius: int) -> np.ndarray | None:
    """Centre of a filled disc of colour `rgb` (an end marker), ignoring thin lines of the same colour.

    Filling each component's outer contour fills the hole the label's text leaves; opening with a
    disc of about the radius then removes lines.
    """
    mask = colour_mask(image, rgb, tol=45).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    filled = np.zeros_like(mask)
    cv2.drawContours(filled, contours, -1, 1, thickness=-1)
    k = max(3, int(radius * 0.9)) | 1
    mask = cv2.morphologyEx(filled, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    return blob_centre(mask, min_area=max(4, int(0.25 * np.pi * radius**2)))


def find_start(image: np.ndarray, radius: int, near: np.ndarray | None = None) -> np.ndarray | None:
    """The gripper's black dot with a white rim: a small near-black blob with white around it."""
    mask = colour_mask(image, (0, 0, 0), tol=14).astype(np.uint8)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    r = max(3, radius // 2)
    white = colour_mask(image, (255, 255, 255), tol=45)  # the rim blurs when the client resizes
    best, best_d = None, np.inf
    for i in range(1, n):
        area = stats[i, cv2.CC_STAT_AREA]
        if not 0.3 * np.pi * r * r <= area <= 2.5 * np.pi * r * r:
            continue
        c = centroids[i]
        u0, v0 = int(round(c[0])), int(round(c[1]))
        ring = white[max(0, v0 - r - 3): v0 + r + 4, max(0, u0 - r - 3): u0 + r + 4]
        if ring.mean() < 0.08:  # the digits in the end discs are black too, but ringed by colour
            continue
        d = 0.0 if near is None else float(np.linalg.norm(c - near))
        if d < best_d:
            best, best_d = c, d
    return best


def _filled(mask: np.ndarray) -> np.ndarray:
    """`mask` with every component's outer contour filled (a ring becomes a disc)."""
    m = mask.astype(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = np.zeros_like(m)
    cv2.drawContours(out, contours, -1, 1, thickness=-1)
    return out.astype(bool)


def _push_target(obj: tuple[np.ndarray, float], goal: np.ndarray,
                 grip: np.ndarray | None) -> tuple[np.ndarray, str]:
    """Push or pull: the contact point behind the object (seen from the goal) until the gripper is there; then the goal.

    `obj` is (centre, size px). The gripper counts as in place when it lies behind the object
    (at least 0.4 size back along the goal direction) and within 0.5 size of the push line.

    Example:
        >>> t, kind = _push_target((np.array([100.0, 100.0]), 20.0), np.array([100.0, 200.0]), None)
        >>> t.tolist(), kind
        ([100.0, 82.0], 'contact point behind the object')
    """
    centre, size = obj
    d = goal - centre
    dist = float(np.linalg.norm(d))
    if dist < 1e-6:
        return goal, "goal"
    d = d / dist
    contact = centre - 0.9 * size * d
    if grip is not None:
        rel = grip - centre
        along, across = float(rel @ d), abs(float(rel[0] * d[1] - rel[1] * d[0]))
        if along <= -0.4 * size and across <= 0.5 * size:
            return goal, "goal"
    return contact, "contact point behind the object"


def decode_request(request: dict[str, Any]) -> tuple[list[np.ndarray], str, dict[str, Any] | None]:
    """(RGB images, prompt text, JSON schema or None) of one chat-completions request."""
    images, text = [], ""
    for message in request.get("messages", []):
        content = message.get("content")
        if isinstance(content, str):
            text += content
            continue
        for part in content or []:
            if part.get("type") == "text":
                text += part.get("text", "")
            elif part.get("type") == "image_url":
                url = part.get("image_url", {}).get("url", "")
                data = base64.b64decode(url.split(",", 1)[1]) if "," in url else b""
                bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                if bgr is not None:
                    images.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    schema = (request.get("response_format") or {}).get("json_schema", {}).get("schema")
    return images, text, schema


_COLOUR_WORDS = ("red", "green", "blue", "yellow")


def _task_line(prompt: str) -> str:
    """The instruction of the prompt's "The task is: ..." line, lower case ("" without one)."""
    m = re.search(r"The task is:\s*(.+)", prompt)
    return m.group(1).strip().lower() if m else ""


def _task_kind(prompt: str) -> str:
    """"push" for push and pull instructions (the gripper drives the object along the table), else "pick"."""
    return "push" if re.match(r"(push|pull)\b", _task_line(prompt)) else "pick"


def _task_colours(prompt: str) -> tuple[str | None, str | None]:
    """(object colour word, goal colour word) from the prompt's "The task is: ..." line."""
    words = re.findall(r"\b(" + "|".join(_COLOUR_WORDS) + r")\b", _task_line(prompt))
    obj = words[0] if words else None
    goal = words[1] if len(words) > 1 else None
    return obj, goal


@dataclass
class PixelPolicy:
    """The image-only decision rule (see the module docstring); `answer(request) -> reply text`.

    Attributes:
        min_gain_px: a nudge must bring the gripper's disc this much closer to the target
            (pixels on a 512 px frame, scaled to the image) to be chosen over "none".
    """

    min_gain_px: float = 6.0

    def answer(self, request: dict[str, Any]) -> str:
        images, prompt, schema = decode_request(request)
        props = (schema or {}).get("properties", {})
        if "action" in props or '"action"' in prompt and "chosen_trajectory" not in prompt:
            return json.dumps({"reasoning": "pixel: mobile commands are not read from pixels",
                               "action": {"move": None, "rotate": None, "grip": None}})
        options = list(props.get("chosen_trajectory", {}).get("enum", []))
        if not options:
            options = re.findall(r'^- "([^"]+)":', prompt, flags=re.M)
        if not images:
            return self._reply("none", "pixel: no image in the request", primitive=False)
        image = images[-1]
        if any(o in PRIMITIVES for o in options):
            return self._primitive(image, prompt)
        return self._pivot(image, prompt, [o for o in options if o in PALETTE])

    # ------------------------------------------------------------------ scene
    def _scene(self, image: np.ndarray, prompt: str, near: np.ndarray | None,
               drawn: tuple[tuple[int, int, int], ...] = ()) -> dict[str, Any]:
        """Object, goal and gripper dot in the image; `drawn`: marker colours to keep out of the object's mask."""
        radius = marker_radius(min(image.shape[:2]))
        obj_word, goal_word = _task_colours(prompt)
        obj = None
        if obj_word in ("red", "blue", "yellow"):
            mask = colour_mask(image, obj_word)
            for rgb in drawn:  # a blue cube under blue paths: the drawn pixels are not the cube
                mask &= ~colour_mask(image, rgb, tol=45)
            obj = _blob_box(mask)
        goal_mask = colour_mask(image, GOAL_RGB, tol=60)
        if goal_word == "green":
            goal_mask |= colour_mask(image, "green")
        elif goal_word == "red" and obj_word != "red":  # a red and white target: fill its outer ring
            goal_mask |= _filled(colour_mask(image, "red"))
        goal = blob_centre(goal_mask, min_area=6)
        grip = find_start(image, radius, near)
        return {"radius": radius, "object": obj, "goal": goal, "grip": grip, "kind": _task_kind(prompt)}

    @staticmethod
    def _target(scene: dict[str, Any]) -> tuple[np.ndarray | None, str]:
        obj, goal, grip = scene["object"], scene["goal"], scene["grip"]
        if scene.get("kind") == "push" and obj is not None and goal is not None:
            return _push_target(obj, goal, grip)
        if obj is not None and grip is not None and np.linalg.norm(grip - obj[0]) <= 0.6 * obj[1]:
            return (goal, "goal") if goal is not None else (None, "none")
        if obj is not None:  # reach above it first, then straight down onto it
            centre, size = obj
            if grip is not None and abs(grip[0] - centre[0]) <= 0.25 * size:
                return centre, "object"
            return centre - np.array([0.0, 0.6 * size]), "above the object"
        return (goal, "goal") if goal is not None else (None, "none")

    def _reply(self, choice: str, reasoning: str, *, primitive: bool) -> str:
        out: dict[str, Any] = {"reasoning": reasoning, "chosen_trajectory": choice}
        if primitive:
            out["gripper_state"] = "open"
        return json.dumps(out)

    # ------------------------------------------------------------------ pivot
    def _pivot(self, image: np.ndarray, prompt: str, colours: list[str]) -> str:
        radius = marker_radius(min(image.shape[:2]))
        ends = {c: find_disc(image, PALETTE[c], radius) for c in colours}
        found = {c: e for c, e in ends.items() if e is not None}
        centre = np.mean(list(found.values()), axis=0) if found else None
        scene = self._scene(image, prompt, centre, drawn=tuple(PALETTE[c] for c in colours))
        target, kind = self._target(scene)
        if target is None or not found:
            return self._reply("none", f"pixel: no target or no path ends found (ends: {sorted(found)})",
                               primitive=False)
        dist = {c: float(np.linalg.norm(e - target)) for c, e in found.items()}
        best = min(dist, key=dist.get)
        detail = ", ".join(f"{c}={d:.0f}px" for c, d in dist.items())
        return self._reply(best, f"pixel: target {kind} at {np.round(target).tolist()}; end distances {detail}",
                           primitive=False)

    # ------------------------------------------------------------------ primitive
    def _primitive(self, image: np.ndarray, prompt: str) -> str:
        radius = marker_radius(min(image.shape[:2]))
        tips = {n: find_disc(image, rgb, radius) for n, (_, rgb, _) in PRIMITIVE_MARKS.items()}
        pairs = [("Nudge Left", "Nudge Right"), ("Nudge Up", "Nudge Down"), ("Nudge Forward", "Retreat")]
        mids = [(tips[a] + tips[b]) / 2 for a, b in pairs if tips[a] is not None and tips[b] is not None]
        scene = self._scene(image, prompt, np.mean(mids, axis=0) if mids else None,
                            drawn=tuple(rgb for _, rgb, _ in PRIMITIVE_MARKS.values()))
        centre = scene["grip"] if scene["grip"] is not None else (np.mean(mids, axis=0) if mids else None)
        scene["grip"] = centre
        target, kind = self._target(scene)
        if centre is None or target is None:
            return self._reply("none", "pixel: gripper or target not found", primitive=True)
        obj = scene["object"]
        if kind == "object" and obj is not None and np.linalg.norm(centre - obj[0]) <= 0.45 * obj[1]:
            return self._reply("Gripper Close", "pixel: the gripper is on the object", primitive=True)
        now = float(np.linalg.norm(centre - target))
        gains = {n: now - float(np.linalg.norm(t - target)) for n, t in tips.items() if t is not None}
        if not gains:
            return self._reply("none", "pixel: no primitive directions found", primitive=True)
        best = max(gains, key=gains.get)
        scale = min(image.shape[:2]) / 512.0
        if gains[best] < self.min_gain_px * scale:
            return self._reply("none", f"pixel: no nudge helps (best {best} {gains[best]:.0f}px)", primitive=True)
        return self._reply(best, f"pixel: target {kind}; {best} brings the gripper {gains[best]:.0f}px closer",
                           primitive=True)


class PixelVerifierServer(LoopbackChatServer):
    """Loopback OpenAI-compatible server whose every reply is `PixelPolicy.answer(request)`.

    Example:
        >>> with PixelVerifierServer() as server:
        ...     server.base_url.startswith("http://127.0.0.1:"), server.model
        (True, 'eve-pixel')

    Change logs:
        0.1.0: first version.
        0.2.0: on eve_gym.verifiers.loopback (was a ScriptedVLMServer of eve_gym.testing); same replies.
    """

    thread_name = "PixelVerifierServer"

    def __init__(self, policy: PixelPolicy | None = None, *, port: int = 0, model: str = MODEL,
                 api_key: str | None = None) -> None:
        super().__init__(model=model, api_key=api_key, port=port)
        self.policy = policy or PixelPolicy()

    def answer(self, request: dict[str, Any]) -> tuple[int, str, str]:
        try:
            return 200, self.policy.answer(request), "callable"
        except Exception as e:  # noqa: BLE001 - a bad image must come back as an answer the client can log
            logger.exception("pixel verifier failed on a request")
            return 200, json.dumps({"reasoning": f"pixel: error {type(e).__name__}: {e}",
                                    "chosen_trajectory": "none"}), "callable"

    def record(self, entry: dict[str, Any]) -> None:
        """Keeps no request bodies (images): a long run would hold every image in memory."""
        with self._lock:
            self._requests.append({k: v for k, v in entry.items() if k != "json"})


_SHARED: PixelVerifierServer | None = None


def shared_server() -> PixelVerifierServer:
    """This process's pixel server, started on first use (a daemon thread: it ends with the process)."""
    global _SHARED
    if _SHARED is None:
        _SHARED = PixelVerifierServer().start()
    return _SHARED


def main(argv: list[str] | None = None) -> None:
    """``python -m eve_gym.verifiers.pixel_backend [--port N]``: serve until interrupted."""
    p = argparse.ArgumentParser(prog="python -m eve_gym.verifiers.pixel_backend", description=__doc__.split("\n")[0])
    p.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (0 = a free one)")
    args = p.parse_args(argv)
    with PixelVerifierServer(port=args.port) as server:
        print(server.base_url, flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
