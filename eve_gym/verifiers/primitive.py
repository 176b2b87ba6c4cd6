"""PrimitiveVerifier: the VLM picks a recovery primitive, which becomes a (masked) reference chunk.

The generator-agnostic verifier of the EVE paper (appendix "Verifier Ensemble Details"): it sees
the current image (the goal marked on it when known) and a fixed vocabulary of primitives, and
never the base policy's candidates. Two prompt styles:

"arm" (SimplerEnv-like): `PRIMITIVES`; reply `{"reasoning", "chosen_trajectory": name | "none",
"gripper_state": "open" | "close"}`. The motion is a displacement of `magnitude_m` metres in the
CAMERA's view, from `extrinsic_cv` (world->camera; rows of its rotation = camera axes in world):
right = camera x-axis (image right) projected onto the horizontal plane and normalised, left =
-right; forward = viewing direction (z-axis) projected likewise (image-up, -y, for a camera
looking straight down), Retreat = -forward; up / down = world +z / -z whatever the tilt. So
"left" is toward the image's left edge and "forward" into the scene, as the VLM sees it.
`inp.primitive_mapper(displacement, gripper_cmd, H)` turns it into a chunk and mask in action
units (the env knows its controller); nudges leave the gripper to the base policy
(gripper_cmd None) unless `hold_gripper=True`, which holds the state the VLM reports; gripper
primitives pass a zero displacement (the mapper decides whether that holds the arm still).

"mobile" (MS-HAB-like): reply `{"reasoning", "action": {"move", "rotate", "grip"}}`, each -1, 0,
1 or null (grip: -1 hold, 1 drop). A non-null value sets its dim (`base_action_dims` = (forward
velocity, yaw rate), `inp.gripper_index`) to the bound of its sign, 0 to 0; null dims stay masked
out; all null = abstain. rotate +1 = counter-clockwise from above (turn left). `choice` packs the
values as 16*m + 4*r + g with codes -1 -> 0, 0 -> 1, 1 -> 2, null -> 3.

Example:
    >>> import numpy as np
    >>> E = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0.5], [1, 0, 0, 0.3]])  # looks along world +x
    >>> primitive_displacement("Nudge Left", E, 0.05)[0].tolist()
    [0.0, 0.05, 0.0]
    >>> primitive_displacement("nudge forward", E, 0.05)[0].tolist()
    [0.05, 0.0, 0.0]
    >>> primitive_displacement("Gripper Close", E, 0.05)
    (array([0., 0., 0.]), -1.0)

Change logs:
    0.1.0: first version.
"""

from __future__ import annotations

import json
from importlib import resources
from string import Template
from typing import Any, Literal

import cv2
import numpy as np

from eve_gym.ops.legibility import legibility
from eve_gym.seeding import numpy_generator
from eve_gym.verifiers.base import CONTEXT_SUFFIX, VerifierInput, VerifierOutput, abstain, ask_json, timed
from eve_gym.verifiers.parsing import validate_choice
from eve_gym.verifiers.pivot import (
    PALETTE,
    draw_label,
    draw_landmarks,
    draw_start,
    mark_goal,
    marker_radius,
    project_points,
    project_with_depth,
    scene_note,
)

__all__ = [
    "MOBILE_OPTIONS",
    "PRIMITIVES",
    "PRIMITIVE_MARKS",
    "PrimitiveVerifier",
    "build_primitive_prompt",
    "camera_horizontal_axes",
    "mark_goal",
    "mobile_choice",
    "primitive_displacement",
    "primitive_schema",
    "render_primitive_image",
]

PRIMITIVES: dict[str, str] = {
    "Nudge Left": "shift the gripper a little toward the left side of the image",
    "Nudge Right": "shift the gripper a little toward the right side of the image",
    "Nudge Up": "raise the gripper a little, straight up",
    "Nudge Down": "lower the gripper a little, straight down",
    "Nudge Forward": "push the gripper a little further into the scene, away from the camera",
    "Retreat": "pull the gripper a little back out of the scene, toward the camera",
    "Gripper Open": "open the gripper fingers",
    "Gripper Close": "close the gripper fingers",
}
PRIMITIVE_MARKS: dict[str, tuple[str, tuple[int, int, int], str]] = {
    "Nudge Left": ("blue", PALETTE["blue"], "L"),
    "Nudge Right": ("magenta", PALETTE["magenta"], "R"),
    "Nudge Up": ("yellow", PALETTE["yellow"], "U"),
    "Nudge Down": ("cyan", PALETTE["cyan"], "D"),
    "Nudge Forward": ("orange", PALETTE["orange"], "F"),
    "Retreat": ("purple", (150, 70, 255), "B"),
}
"""How each motion primitive is drawn: (colour name, RGB, letter in its end disc). A line from the
gripper to where the primitive would take it (registered: the displacement projected through the
same camera), ending in a disc with the letter."""
_SIGNS = (-1, 0, 1, None)
MOBILE_OPTIONS: dict[str, tuple[int | None, ...]] = {"move": _SIGNS, "rotate": _SIGNS, "grip": (-1, 1, None)}
_UP = np.array([0.0, 0.0, 1.0])


def _horizontal(v: np.ndarray) -> np.ndarray | None:
    h = np.array([v[0], v[1], 0.0])
    n = np.linalg.norm(h)
    return h / n if n > 1e-6 else None


def camera_horizontal_axes(extrinsic_cv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(right, forward): the camera's image-right and viewing directions, flattened to the floor plane.

    Args:
        extrinsic_cv: (3, 4) world->camera; row i of its rotation is camera axis i in world.

    Returns:
        two (3,) unit world vectors with zero z.
    """
    rot = np.asarray(extrinsic_cv, dtype=np.float64)[:3, :3]
    forward = _horizontal(rot[2])
    if forward is None:  # looking straight down or up: "forward" is image-up
        forward = _horizontal(-rot[1])
    right = _horizontal(rot[0])
    if forward is None and right is None:
        raise ValueError("`extrinsic_cv` has no horizontal camera axis")
    if right is None:
        right = np.cross(forward, _UP)
    if forward is None:
        forward = np.cross(_UP, right)
    return right, forward


def primitive_displacement(
    name: str, extrinsic_cv: np.ndarray, magnitude_m: float
) -> tuple[np.ndarray, float | None]:
    """World displacement (metres) and gripper command (+1 open, -1 close, None) of an arm primitive.

    Args:
        name: a `PRIMITIVES` name (case/whitespace-insensitive).
        extrinsic_cv: (3, 4) world->camera of the camera the VLM looked through.
        magnitude_m: length of the nudge.
    """
    label = validate_choice(name, PRIMITIVES)
    if label is None:
        raise ValueError(f"unknown primitive {name!r}; expected one of {list(PRIMITIVES)}")
    if label == "Gripper Open":
        return np.zeros(3), 1.0
    if label == "Gripper Close":
        return np.zeros(3), -1.0
    right, forward = camera_horizontal_axes(extrinsic_cv)
    direction = {
        "Nudge Left": -right,
        "Nudge Right": right,
        "Nudge Up": _UP,
        "Nudge Down": -_UP,
        "Nudge Forward": forward,
        "Retreat": -forward,
    }[label]
    return magnitude_m * direction + 0.0, None


def mobile_choice(action: Any) -> tuple[int, dict[str, int | None]] | None:
    """Validate a mobile "action" object; returns (packed choice index, values) or None if invalid."""
    if not isinstance(action, dict):
        return None
    values: dict[str, int | None] = {}
    for key, allowed in MOBILE_OPTIONS.items():
        raw = action.get(key)
        if isinstance(raw, str):
            raw = None if raw.strip().lower() in ("null", "none", "") else raw.strip()
        try:
            value = None if raw is None else int(float(raw))
        except ValueError:
            return None
        if value not in allowed or (raw is not None and float(raw) != value):
            return None
        values[key] = value
    code = {-1: 0, 0: 1, 1: 2, None: 3}
    return 16 * code[values["move"]] + 4 * code[values["rotate"]] + code[values["grip"]], values


def render_primitive_image(
    inp: VerifierInput,
    *,
    camera: str = "base_camera",
    magnitude_m: float = 0.05,
    mark: bool = True,
    directions: bool = True,
) -> tuple[np.ndarray, dict[str, Any], str, bool]:
    """The Primitive prompt image: goal marker, the primitives' directions from the gripper, measured.

    Args:
        inp: needs `images[camera]`, `camera_params[camera]` and `tcp_pose`.
        camera: the camera the primitives' directions are defined in.
        magnitude_m: nudge length; each direction is drawn as the projection of tcp -> tcp + nudge.
        mark: draw hidden goals (`inp.landmarks` with "drawn"), or `inp.goal_pos` when there are
            no landmarks.
        directions: draw the six nudges (`PRIMITIVE_MARKS`) and the gripper's dot.

    Returns:
        (image, legibility of the drawn directions (`eve_gym.ops.legibility.legibility`), the
        goal note for the prompt ("" when nothing was marked), whether directions were drawn).
    """
    params = inp.camera_params[camera]
    image, note, named = inp.images[camera], "", {}
    if mark and inp.landmarks:
        image, named = draw_landmarks(image, inp, params)
        h, w = image.shape[:2]
        inside = {n: bool(np.isfinite(p).all() and 0 <= p[0] < w and 0 <= p[1] < h) for n, p in named.items()}
        note = scene_note(inp, inside)
    elif mark and inp.goal_pos is not None:
        px = project_points(np.asarray(inp.goal_pos)[None], params["intrinsic_cv"], params["extrinsic_cv"])[0]
        drawn = mark_goal(image, px)
        if drawn is not None:
            image, note = drawn, " The goal location is marked with a green ring and cross."
    tcp = np.asarray(inp.tcp_pose, np.float64)[:3]
    lines, depths = [], []
    for name in PRIMITIVE_MARKS:
        disp, _ = primitive_displacement(name, params["extrinsic_cv"], magnitude_m)
        px, d = project_with_depth(np.stack([tcp, tcp + disp]), params)
        lines.append(px)
        depths.append(d)
    if directions:
        image = np.ascontiguousarray(image.copy())
        size = min(image.shape[:2])
        width, radius = max(1, round(size / 170)), marker_radius(size)
        for px, (_, rgb, _) in zip(lines, PRIMITIVE_MARKS.values()):
            if np.isfinite(px).all():
                a, b = (tuple(int(v) for v in np.round(np.clip(q, -4 * size, 5 * size))) for q in px)
                cv2.line(image, a, b, (255, 255, 255), width + 2, cv2.LINE_AA)
                cv2.line(image, a, b, rgb, width, cv2.LINE_AA)
        for px, (_, rgb, letter) in zip(lines, PRIMITIVE_MARKS.values()):
            if np.isfinite(px).all():
                draw_label(image, tuple(int(v) for v in np.round(np.clip(px[1], -4 * size, 5 * size))), letter,
                           rgb, radius)
        if np.isfinite(lines[0][0]).all():
            draw_start(image, tuple(int(v) for v in np.round(lines[0][0])), radius)
    leg = legibility(lines, size=image.shape[:2], point_depths=depths,
                     depth_image=(inp.depth or {}).get(camera), named_px=named)
    return image, leg, note, directions


def _object(props: dict[str, Any]) -> dict[str, Any]:
    return {"type": "object", "properties": props, "required": list(props), "additionalProperties": False}


def primitive_schema(style: Literal["arm", "mobile"] = "arm") -> dict[str, Any]:
    """JSON schema of the reply for a prompt style (reasoning first, so it is generated first)."""
    if style == "mobile":
        props: dict[str, Any] = {"action": _object({k: {"enum": list(v)} for k, v in MOBILE_OPTIONS.items()})}
    else:
        props = {
            "chosen_trajectory": {"type": "string", "enum": [*PRIMITIVES, "none"]},
            "gripper_state": {"type": "string", "enum": ["open", "close"]},
        }
    return {"title": f"primitive_{style}", **_object({"reasoning": {"type": "string"}, **props})}


def _template(style: str) -> str:
    text = resources.files("eve_gym.verifiers").joinpath("prompts/primitive.txt").read_text(encoding="utf-8")
    sections = {s.split("\n", 1)[0].strip(): s.split("\n", 1)[1] for s in text.split("\n### ")[1:]}
    return sections[style].strip() + "\n"


def build_primitive_prompt(
    instruction: str,
    *,
    style: Literal["arm", "mobile"] = "arm",
    camera: str = "base_camera",
    goal_marked: bool = False,
    num_history: int = 0,
    template: str | None = None,
    goal_note: str | None = None,
    directions_drawn: bool = False,
) -> str:
    """Fill the "arm" or "mobile" section of `prompts/primitive.txt` (`string.Template` syntax).

    `goal_note` replaces the default sentence for a marked goal; `directions_drawn` says that the
    image shows each primitive's direction (`PRIMITIVE_MARKS`).
    """
    images = "You are given one image, the current view."
    if num_history:
        images = f"You are given {num_history + 1} images from the same camera, oldest first; "
        images += "the last one is the current view."
    goal = " The goal location is marked with a green ring and cross." if goal_marked else ""
    if goal_note is not None:
        goal = goal_note
    arrows = ""
    if directions_drawn:
        arrows = (" Each motion primitive is drawn from the gripper (the black dot with a white rim) as a line to "
                  "where it would move the gripper, ending in a lettered disc: "
                  + ", ".join(f'{letter} = "{n}" ({c})' for n, (c, _, letter) in PRIMITIVE_MARKS.items()) + ".")
    options = [*PRIMITIVES, "none"]
    return Template(template or _template(style)).substitute(
        instruction=instruction.strip(),
        camera=camera,
        images_note=images,
        goal_note=goal,
        arrows_note=arrows,
        primitive_lines="\n".join(f'- "{k}": {v}.' for k, v in PRIMITIVES.items()),
        options=", ".join(f'"{o}"' for o in options),
        schema=json.dumps(primitive_schema(style)),
    )


class PrimitiveVerifier:
    """Generator-agnostic verifier: the VLM picks a recovery primitive from a fixed vocabulary.

    It acts only when called and costs one VLM request with 1 + `history_frames` images. Reads
    `images[camera]`, `camera_params[camera]`, `goal_pos`, `history` and `primitive_mapper`
    ("arm" style) or `gripper_index`, `action_low/high` ("mobile" style). The returned mask
    covers only the dims the primitive defines, so aggregation steers only those.

    Example:
        >>> v = PrimitiveVerifier(client=None)
        >>> v.name, v.uses_candidates
        ('primitive', False)

    Change logs:
        0.1.0: first version.
    """

    name = "primitive"
    uses_candidates = False
    uses_images = True

    def __init__(
        self,
        client: Any,
        *,
        camera: str = "base_camera",
        magnitude_m: float = 0.05,
        noise_std: float = 0.0,
        seed: int = 0,
        history_frames: int = 0,
        mark_goal: bool = True,
        style: Literal["arm", "mobile"] = "arm",
        base_action_dims: tuple[int, int] | None = None,
        hold_gripper: bool = False,
        prompt_template: str | None = None,
        draw_directions: bool = True,
    ) -> None:
        """Configure the verifier (no request is made here).

        Args:
            client: a `VLMClient` (anything with `achat(prompt, images, json_schema)`).
            camera: the camera the VLM sees; primitive directions are defined in its view.
            magnitude_m: nudge length in metres; raise it when nudges are too small to matter.
            noise_std: std (metres) of Gaussian noise on the nudge displacement (paper's "Traj Perturb").
            seed: seeds that noise.
            history_frames: past frames sent before the current one (the paper's ablation: 0-3).
            mark_goal: draw `inp.goal_pos` on the image when it projects inside it.
            style: "arm" (nudges) or "mobile" (base move/rotate/grip, MS-HAB).
            base_action_dims: ("mobile" only) action dims of base forward velocity and yaw rate.
            hold_gripper: ("arm" only) nudges also command the gripper state the VLM reports.
            prompt_template: replaces the style's section of `prompts/primitive.txt`.
            draw_directions: ("arm" only) draw each nudge's direction from the gripper.
        """
        if magnitude_m <= 0:
            raise ValueError(f"`magnitude_m` must be > 0, got {magnitude_m}")
        if noise_std < 0:
            raise ValueError(f"`noise_std` must be >= 0, got {noise_std}")
        if history_frames < 0:
            raise ValueError(f"`history_frames` must be >= 0, got {history_frames}")
        if style not in ("arm", "mobile"):
            raise ValueError(f"`style` must be 'arm' or 'mobile', got {style!r}")
        if style == "mobile" and base_action_dims is None:
            raise ValueError("`base_action_dims` is required with style='mobile', got None")
        self.client, self.camera, self.magnitude_m, self.noise_std = client, camera, magnitude_m, noise_std
        self.history_frames, self.mark_goal, self.style = history_frames, mark_goal, style
        self.base_action_dims, self.hold_gripper = base_action_dims, hold_gripper
        self.prompt_template, self.draw_directions = prompt_template, draw_directions
        self._rng = np.random.default_rng(seed)

    def reseed(self, seed: int) -> None:
        """Re-seeds the noise generator from the episode seed (called at every ``reset(seed=...)``)."""
        self._rng = numpy_generator(seed, self.name)

    def _horizon(self, inp: VerifierInput) -> int | None:
        if inp.candidates is not None:
            return int(np.asarray(inp.candidates).shape[1])
        return inp.meta.get("chunk_size")

    def _check(self, inp: VerifierInput) -> str | None:
        if self.camera not in inp.images or self.camera not in inp.camera_params:
            return f"camera {self.camera!r} not in the input images/camera_params"
        if self._horizon(inp) is None:
            return "chunk size unknown: no candidates and no meta['chunk_size']"
        if self.style == "arm" and inp.primitive_mapper is None:
            return "no primitive mapper"
        if self.style == "mobile" and inp.gripper_index is None:
            return "no gripper action dim"
        return None

    def view(self, inp: VerifierInput) -> str:
        """The image key this verifier draws on: the context view of its camera when the input has one."""
        key = self.camera + CONTEXT_SUFFIX
        return key if key in inp.images and key in inp.camera_params else self.camera

    def _images(self, inp: VerifierInput) -> tuple[np.ndarray, list[np.ndarray], str, bool, dict[str, Any]]:
        image, leg, note, drawn = render_primitive_image(
            inp, camera=self.view(inp), magnitude_m=self.magnitude_m, mark=self.mark_goal,
            directions=self.draw_directions and self.style == "arm")
        past = [f[self.camera] for f in inp.history if self.camera in f]
        past = past[max(0, len(past) - self.history_frames) :] if self.history_frames else []
        return image, [*past, image], note, drawn, leg

    async def averify(self, inp: VerifierInput) -> VerifierOutput:
        """Pick a primitive with the VLM; see the class docstring. Never raises for server/parse problems."""
        return await timed(self._verify(inp))

    async def _verify(self, inp: VerifierInput) -> VerifierOutput:
        problem = self._check(inp)
        if problem is not None:
            return abstain(self.name, "error", error=problem)
        image, images, note, drawn, leg = self._images(inp)
        leg["view"] = inp.meta.get("view")
        prompt = build_primitive_prompt(
            inp.instruction, style=self.style, camera=self.camera, goal_marked=bool(note),
            num_history=len(images) - 1, template=self.prompt_template, goal_note=note,
            directions_drawn=drawn,
        )  # fmt: skip
        reply = await ask_json(
            self.name, self.client, prompt, images, primitive_schema(self.style), image_sent=image
        )
        if reply.failure is not None:
            reply.failure.legibility = leg
            return reply.failure
        decide = self._decide_mobile if self.style == "mobile" else self._decide_arm
        out = decide(inp, reply.data, reply.fields)
        if not out.abstained:
            out.parse_status = reply.status
        out.legibility = leg
        return out

    def _decide_arm(self, inp: VerifierInput, data: dict[str, Any], common: dict[str, Any]) -> VerifierOutput:
        label = validate_choice(data.get("chosen_trajectory"), [*PRIMITIVES, "none"])
        if label is None:
            return abstain(
                self.name, "failed", error=f"invalid choice {data.get('chosen_trajectory')!r}", **common
            )
        if label == "none":
            return abstain(self.name, "abstain", **common)
        disp, grip = primitive_displacement(
            label, inp.camera_params[self.view(inp)]["extrinsic_cv"], self.magnitude_m
        )
        if grip is None and self.noise_std > 0:
            disp = disp + self._rng.normal(0.0, self.noise_std, size=3)
        state = validate_choice(data.get("gripper_state"), ["open", "close"])
        if grip is None and self.hold_gripper and state is not None:
            grip = 1.0 if state == "open" else -1.0
        horizon = int(self._horizon(inp))
        trajectory, mask = inp.primitive_mapper(disp, grip, horizon)
        trajectory, mask = self._checked(inp, trajectory, mask, horizon)
        return VerifierOutput(
            self.name,
            trajectory,
            mask=mask,
            choice=list(PRIMITIVES).index(label),
            choice_label=label,
            **common,
        )

    def _decide_mobile(
        self, inp: VerifierInput, data: dict[str, Any], common: dict[str, Any]
    ) -> VerifierOutput:
        parsed = mobile_choice(data.get("action"))
        if parsed is None:
            return abstain(self.name, "failed", error=f"invalid action {data.get('action')!r}", **common)
        choice, values = parsed
        label = ",".join(f"{k}={'null' if v is None else v}" for k, v in values.items())
        if all(v is None for v in values.values()):
            return abstain(self.name, "abstain", **common)
        low, high = np.asarray(inp.action_low, np.float32), np.asarray(inp.action_high, np.float32)
        horizon, dims = int(self._horizon(inp)), (*self.base_action_dims, inp.gripper_index)
        trajectory = np.zeros((horizon, len(low)), np.float32)
        mask = np.zeros_like(trajectory, dtype=bool)
        for dim, value in zip(dims, values.values()):
            if value is not None:
                trajectory[:, dim] = value * (high[dim] if value > 0 else -low[dim])
                mask[:, dim] = True
        return VerifierOutput(self.name, trajectory, mask=mask, choice=choice, choice_label=label, **common)

    def _checked(
        self, inp: VerifierInput, trajectory: np.ndarray, mask: np.ndarray, horizon: int
    ) -> tuple[np.ndarray, np.ndarray]:
        shape = (horizon, len(np.atleast_1d(inp.action_low)))
        trajectory, mask = np.asarray(trajectory, np.float32), np.asarray(mask, bool)
        if trajectory.shape != shape or mask.shape != shape:
            got = f"{trajectory.shape} and {mask.shape}"
            raise ValueError(f"`primitive_mapper` must return (H, A) = {shape} arrays, got {got}")
        return trajectory, mask
