"""PivotVerifier: the VLM picks one of a few diverse base-policy trajectories drawn on the camera image.

The generator-conditioned verifier of the EVE paper (appendix "Verifier Ensemble Details"):

1. choose `num_paths` (5 in the paper) of the K candidate chunks that are maximally diverse under
   cosine distance (`select_diverse`, from `eve_gym.ops.selection`);
2. project their decoded TCP paths (`VerifierInput.paths`, world frame) into the camera image
   (`project_points`, re-exported from `eve_gym.ops.camera`: pixel = K @ E @ [p, 1] / depth)
   and draw them as coloured polylines with an end marker (`draw_paths`);
   optional Gaussian noise (`traj_perturb`, metres) jitters the drawn points, never row 0;
3. ask the VLM for JSON `{"reasoning": str, "chosen_trajectory": colour | "none"}`;
4. answer with the chosen candidate chunk (`choice` = its index among the K), or abstain.

Colours: a fixed palette whose first n entries are used for n paths: blue, magenta, yellow, cyan,
orange, then red and green (so 3 paths are blue, magenta, yellow; 5 add cyan and orange). The
paper's SimplerEnv set was red, orange, blue, cyan, magenta; ours puts red and green last because
the tabletop tasks' cube is red and their goal marker green (a red path ending on a red cube cannot
be told from it), and keeps orange late because the table is wood. A prefix of one palette keeps
every colour's meaning the same when `num_paths` changes. Each end marker also carries the path's
number (1 = the first colour), so colours are never the only cue.

The image is the task's framed verifier view (`eve_gym.verifiers.inputs.render_view`: the sensor
camera turned and zoomed onto the gripper, the candidates and the named objects); goals that the
scene hides from cameras are drawn as a green ring with a cross (`inp.landmarks`), and every call
measures what the image carries (`eve_gym.ops.legibility.legibility`, in `VerifierOutput.legibility`).

Example:
    >>> import numpy as np
    >>> chunks = np.array([[[1.0, 0.0]], [[0.9, 0.1]], [[0.0, 1.0]], [[-1.0, 0.0]]], np.float32)
    >>> select_diverse(chunks, 3).tolist()  # seed: farthest from the mean; then farthest point
    [3, 0, 2]
    >>> K = np.array([[100.0, 0.0, 64.0], [0.0, 100.0, 64.0], [0.0, 0.0, 1.0]])
    >>> E = np.hstack([np.eye(3), [[0.0], [0.0], [1.0]]])  # camera 1 m behind the world origin
    >>> project_points(np.array([[0.1, 0.0, 1.0], [0.0, 0.0, -2.0]]), K, E).tolist()
    [[69.0, 64.0], [nan, nan]]
    >>> path_colours(3)
    ['blue', 'magenta', 'yellow']

Change logs:
    0.1.0: first version.
"""

from __future__ import annotations

import json
from importlib import resources
from string import Template
from typing import Any

import cv2
import numpy as np

from eve_gym.ops.camera import project_points
from eve_gym.ops.legibility import legibility
from eve_gym.ops.selection import select_diverse, select_legible
from eve_gym.seeding import numpy_generator
from eve_gym.verifiers.base import VerifierInput, VerifierOutput, abstain, ask_json, timed
from eve_gym.verifiers.parsing import validate_choice

__all__ = [
    "GOAL_RGB",
    "PALETTE",
    "PivotVerifier",
    "build_pivot_prompt",
    "OBJECT_ARROW_RGB",
    "draw_edge_arrow",
    "draw_label",
    "draw_landmarks",
    "draw_paths",
    "draw_start",
    "mark_goal",
    "marker_radius",
    "path_colours",
    "pivot_schema",
    "project_points",
    "project_with_depth",
    "render_pivot_image",
    "scene_note",
]

PALETTE: dict[str, tuple[int, int, int]] = {
    "blue": (30, 80, 255),
    "magenta": (230, 0, 230),
    "yellow": (255, 230, 0),
    "cyan": (0, 220, 230),
    "orange": (255, 140, 0),
    "red": (230, 25, 25),
    "green": (20, 200, 40),
}
GOAL_RGB = (0, 255, 0)
"""Colour of the drawn goal marker (ring and cross)."""
_NUMBER_WORDS = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven"}


def path_colours(n: int) -> list[str]:
    """The first `n` colour names of `PALETTE` (1 <= n <= 7)."""
    if not 1 <= n <= len(PALETTE):
        raise ValueError(f"`n` must be in [1, {len(PALETTE)}], got {n}")
    return list(PALETTE)[:n]


def _colour(c: str | tuple[int, int, int]) -> tuple[int, int, int]:
    return PALETTE[c] if isinstance(c, str) else tuple(int(v) for v in c)


def _text_colour(rgb: tuple[int, int, int]) -> tuple[int, int, int]:
    return (0, 0, 0) if 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2] > 140 else (255, 255, 255)


def marker_radius(size: int) -> int:
    """End-marker radius in pixels for an image whose shorter side is `size` (13 px at 512)."""
    return max(4, round(size / 40))


def draw_label(image: np.ndarray, centre: tuple[int, int], text: str, rgb: tuple[int, int, int], radius: int) -> None:
    """Filled disc of `rgb` with a white rim and `text` centred on it, drawn in place."""
    cv2.circle(image, centre, radius + 2, (255, 255, 255), -1, cv2.LINE_AA)
    cv2.circle(image, centre, radius, rgb, -1, cv2.LINE_AA)
    if text:
        scale = radius / 22.0 * (1.0 if len(text) == 1 else 0.75)
        thick = max(1, round(radius / 7))
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        org = (centre[0] - tw // 2, centre[1] + th // 2)
        cv2.putText(image, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, _text_colour(rgb), thick, cv2.LINE_AA)


def draw_start(image: np.ndarray, centre: tuple[int, int], radius: int) -> None:
    """The gripper's current position: a black dot with a white rim, drawn in place."""
    cv2.circle(image, centre, max(3, radius // 2) + 2, (255, 255, 255), -1, cv2.LINE_AA)
    cv2.circle(image, centre, max(3, radius // 2), (0, 0, 0), -1, cv2.LINE_AA)


def draw_paths(
    image: np.ndarray,
    paths_px: list[np.ndarray],
    colours: list[str | tuple[int, int, int]],
    *,
    end_markers: bool = True,
    orientations: list[np.ndarray | None] | None = None,
    start_marker: bool = True,
    thickness: int | None = None,
    labels: list[str] | None = None,
) -> np.ndarray:
    """Draw pixel paths as anti-aliased polylines with a (numbered) marker at each path's end.

    Every line is drawn before any marker, so no path hides another's end.

    Args:
        image: (H, W, 3) uint8 RGB; not modified.
        paths_px: per path a (P, 2) float array of (u, v) pixels; NaN points split the line.
        colours: per path a `PALETTE` name or an RGB tuple.
        end_markers: draw a filled disc with a white rim at the last finite point (the final
            gripper position), carrying the path's label.
        orientations: per path an optional (2,) image-plane direction of the gripper at the end,
            drawn as a short tick from the end marker.
        start_marker: draw a black dot with a white rim at the first finite point of the first path.
        thickness: line width in pixels; default scales with the image (3 px at 512 px).
        labels: per path the text in its end marker; default "1", "2", ...

    Returns:
        (H, W, 3) uint8 RGB copy with the overlay.
    """
    if len(colours) != len(paths_px):
        raise ValueError(f"`colours` must have one entry per path ({len(paths_px)}), got {len(colours)}")
    labels = [str(i + 1) for i in range(len(paths_px))] if labels is None else labels
    out = np.ascontiguousarray(image.copy())
    size = min(out.shape[:2])
    width = thickness or max(1, round(size / 170))
    radius = marker_radius(size)
    pts_all = [np.clip(np.asarray(p, dtype=np.float64), -4 * size, 5 * size) for p in paths_px]
    for pts, colour in zip(pts_all, colours):
        finite = np.isfinite(pts).all(axis=1)
        for segment in np.split(pts, np.flatnonzero(~finite)):
            segment = segment[np.isfinite(segment).all(axis=1)]
            if len(segment) >= 2:
                fixed = np.round(segment * 16).astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(out, [fixed], False, (255, 255, 255), width + 2, cv2.LINE_AA, shift=4)
                cv2.polylines(out, [fixed], False, _colour(colour), width, cv2.LINE_AA, shift=4)
    for i, (pts, colour) in enumerate(zip(pts_all, colours)):
        finite = np.isfinite(pts).all(axis=1)
        if not finite.any():
            continue
        rgb = _colour(colour)
        end = tuple(int(v) for v in np.round(pts[finite][-1]))
        if orientations is not None and orientations[i] is not None:
            d = np.asarray(orientations[i], np.float64)
            tip = np.round(pts[finite][-1] + 2.5 * radius * d / max(np.linalg.norm(d), 1e-9)).astype(int)
            cv2.line(out, end, tuple(int(v) for v in tip), rgb, width + 1, cv2.LINE_AA)
        if end_markers:
            draw_label(out, end, labels[i], rgb, radius)
    if start_marker and pts_all:
        first = pts_all[0][np.isfinite(pts_all[0]).all(axis=1)]
        if len(first):
            draw_start(out, tuple(int(v) for v in np.round(first[0])), radius)
    return out


def mark_goal(image: np.ndarray, goal_px: np.ndarray) -> np.ndarray | None:
    """Draw a green ring with a cross at `goal_px` (u, v); None when it is not inside the image."""
    h, w = image.shape[:2]
    if not np.isfinite(goal_px).all() or not (0 <= goal_px[0] < w and 0 <= goal_px[1] < h):
        return None
    out = np.ascontiguousarray(image.copy())
    c, r = tuple(int(v) for v in np.round(goal_px)), max(4, round(min(h, w) / 25))
    cv2.circle(out, c, r + 1, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.circle(out, c, r, GOAL_RGB, 2, cv2.LINE_AA)
    cv2.drawMarker(out, c, GOAL_RGB, cv2.MARKER_CROSS, r, 1, cv2.LINE_AA)
    return out


def project_with_depth(points: np.ndarray, params: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(pixels (..., 2), camera depth (...)) of world points under one camera's `params`."""
    pts = np.asarray(points, np.float64)
    e = np.asarray(params["extrinsic_cv"], np.float64)
    depth = pts @ e[:, :3].T[:, 2] + e[2, 3]
    return project_points(pts, params["intrinsic_cv"], params["extrinsic_cv"]), depth


OBJECT_ARROW_RGB = (255, 0, 0)
"""Colour of the border arrow toward a named object outside the frame (the goal's is `GOAL_RGB`)."""


def draw_edge_arrow(image: np.ndarray, target_px: np.ndarray, rgb: tuple[int, int, int]) -> bool:
    """Draws, in place, a triangle at the image border pointing from the centre toward `target_px`.

    Returns False (nothing drawn) when the direction is undefined (NaN or at the centre).
    """
    h, w = image.shape[:2]
    c = np.array([w / 2.0, h / 2.0])
    d = np.asarray(target_px, np.float64) - c
    if not np.isfinite(d).all() or np.linalg.norm(d) < 1e-6:
        return False
    size = min(h, w)
    r = marker_radius(size)
    inset = 2.2 * r
    t = min((w / 2.0 - inset) / abs(d[0]) if d[0] else np.inf, (h / 2.0 - inset) / abs(d[1]) if d[1] else np.inf)
    tip = c + t * d
    u = d / np.linalg.norm(d)
    n = np.array([-u[1], u[0]])
    base = tip - 1.8 * r * u
    tri = np.round(np.stack([tip + 0.6 * r * u, base + r * n, base - r * n])).astype(np.int32)
    cv2.fillConvexPoly(image, tri, (0, 0, 0), cv2.LINE_AA)
    inner = np.round(np.stack([tip + 0.2 * r * u, base + 0.65 * r * n + 0.25 * r * u,
                               base - 0.65 * r * n + 0.25 * r * u])).astype(np.int32)
    cv2.fillConvexPoly(image, inner, rgb, cv2.LINE_AA)
    return True


def _in_frame(px: np.ndarray, shape: tuple[int, ...]) -> bool:
    h, w = shape[:2]
    return bool(np.isfinite(px).all() and 0 <= px[0] < w and 0 <= px[1] < h)


def draw_landmarks(image: np.ndarray, inp: VerifierInput, params: dict[str, np.ndarray]) -> tuple[np.ndarray, dict]:
    """Marks the named objects and goals the image must show; returns the image and name -> pixel.

    A goal the scene hides from cameras ("drawn" in `inp.landmarks`) gets a green ring and cross;
    any landmark outside the frame gets a border arrow pointing toward it (green for a goal,
    `OBJECT_ARROW_RGB` for an object).
    """
    named: dict[str, np.ndarray] = {}
    out = np.ascontiguousarray(image.copy())
    for name, mark in (inp.landmarks or {}).items():
        pos = np.asarray(mark["pos"], np.float64)[None]
        px = project_points(pos, params["intrinsic_cv"], params["extrinsic_cv"])[0]
        named[name] = px
        if _in_frame(px, out.shape):
            if mark.get("drawn"):
                out = mark_goal(out, px)
        else:
            draw_edge_arrow(out, px, GOAL_RGB if mark.get("kind") == "goal" else OBJECT_ARROW_RGB)
    return out, named


def scene_note(inp: VerifierInput, named_in_frame: dict[str, bool] | None = None) -> str:
    """What the image shows beyond the camera: the zoom, each drawn landmark, and any outside the frame."""
    notes = []
    if (inp.meta.get("view") or {}).get("framed"):
        notes.append("It is zoomed onto the gripper and the objects of the task.")
    for name, mark in (inp.landmarks or {}).items():
        if not (named_in_frame or {}).get(name, False):
            colour = "green" if mark.get("kind") == "goal" else "red"
            notes.append(f"The {name} is outside this view; a {colour} arrow at the image border points toward it.")
        elif mark.get("drawn"):
            notes.append(f"The {name} is not a visible object; it is marked with a green ring and a cross.")
    return (" " + " ".join(notes)) if notes else ""


def render_pivot_image(
    inp: VerifierInput,
    idx: np.ndarray | list[int],
    *,
    camera: str = "base_camera",
    perturb_std: float = 0.0,
    rng: np.random.Generator | None = None,
    with_legibility: bool = False,
) -> np.ndarray | tuple[np.ndarray, dict[str, Any]]:
    """Draw `inp.paths[idx]` on `inp.images[camera]` in `path_colours(len(idx))`, numbered 1..n.

    Hidden goals among `inp.landmarks` are marked first, then the paths (white-edged lines, then
    numbered end markers), then the gripper's start dot.

    Args:
        inp: needs `images[camera]`, `camera_params[camera]` and `paths` (K, P, 3).
        idx: candidate indices to draw, in colour order.
        camera: which camera to draw on.
        perturb_std: std (metres) of Gaussian noise added to every path point except row 0.
        rng: noise source (required when `perturb_std` > 0).
        with_legibility: also return `eve_gym.ops.legibility.legibility` of the drawn image
            (depth test against `inp.depth[camera]` when present).
    """
    if inp.paths is None:
        raise ValueError("`inp.paths` is None; decode the candidates into TCP paths first")
    paths = np.asarray(inp.paths, dtype=np.float64)[np.asarray(idx)]
    if perturb_std > 0:
        if rng is None:
            raise ValueError("`rng` is required when `perturb_std` > 0")
        noise = rng.normal(0.0, perturb_std, size=paths.shape)
        noise[:, 0] = 0.0
        paths = paths + noise
    params = inp.camera_params[camera]
    projected = [project_with_depth(p, params) for p in paths]
    pixels = [px for px, _ in projected]
    image, named = draw_landmarks(inp.images[camera], inp, params)
    image = draw_paths(image, pixels, path_colours(len(pixels)))
    if not with_legibility:
        return image
    leg = legibility(pixels, size=image.shape[:2], point_depths=[d for _, d in projected],
                     depth_image=(inp.depth or {}).get(camera), named_px=named)
    return image, leg


def pivot_schema(colours: list[str]) -> dict[str, Any]:
    """JSON schema of the reply: reasoning first (so it is generated before the choice)."""
    return {
        "title": "pivot_choice",
        "type": "object",
        "properties": {
            "reasoning": {"type": "string"},
            "chosen_trajectory": {"type": "string", "enum": [*colours, "none"]},
        },
        "required": ["reasoning", "chosen_trajectory"],
        "additionalProperties": False,
    }


def _load_template() -> str:
    return resources.files("eve_gym.verifiers").joinpath("prompts/pivot.txt").read_text(encoding="utf-8")


def build_pivot_prompt(
    instruction: str,
    colours: list[str],
    *,
    camera: str = "base_camera",
    template: str | None = None,
    scene: str = "",
) -> str:
    """Fill the Pivot template (`prompts/pivot.txt`, `string.Template` syntax) for these colours.

    `scene` is appended to the image description (see `scene_note`); a custom template without a
    ``$scene_note`` placeholder ignores it.
    """
    options = [*colours, "none"]
    return Template(template or _load_template()).substitute(
        instruction=instruction.strip(),
        camera=camera,
        count=_NUMBER_WORDS.get(len(colours), str(len(colours))),
        colour_names=", ".join(colours[:-1]) + f" and {colours[-1]}" if len(colours) > 1 else colours[0],
        numbered=", ".join(f"{i + 1} {c}" for i, c in enumerate(colours)),
        choice_lines="\n".join(f'- "{c}": follow the {c} path (number {i + 1}).' for i, c in enumerate(colours)),
        options=", ".join(f'"{o}"' for o in options),
        schema=json.dumps(pivot_schema(colours)),
        example=colours[0],
        scene_note=scene,
    )


class PivotVerifier:
    """Generator-conditioned verifier: the VLM picks one of `num_paths` drawn candidate paths.

    It acts only when called (the ensemble calls it when STAC triggers) and costs one VLM request
    with one image. Reads `candidates`, `paths`, `images[camera]` and `camera_params[camera]`;
    with fewer than `num_paths` candidates it draws them all.

    Example:
        >>> v = PivotVerifier(client=None, num_paths=3)
        >>> v.name, v.uses_candidates
        ('pivot', True)

    Change logs:
        0.1.0: first version.
    """

    name = "pivot"
    uses_candidates = True
    uses_images = True

    def __init__(
        self,
        client: Any,
        *,
        num_paths: int = 5,
        camera: str = "base_camera",
        traj_perturb: float = 0.0,
        seed: int = 0,
        prompt_template: str | None = None,
        min_separation_px: float | None = 20.0,
    ) -> None:
        """Configure the verifier (no request is made here).

        Args:
            client: a `VLMClient` (anything with `achat(prompt, images, json_schema)`).
            num_paths: paths drawn, 1-7; the paper uses 5 (its ablation: 5 beats 3).
            camera: the camera whose image is annotated; pick the one that sees the gripper.
            traj_perturb: std in metres of noise on drawn points (paper: 0.01 SimplerEnv).
            seed: seeds the perturbation noise, so runs replay.
            prompt_template: replaces `prompts/pivot.txt` (same `$` placeholders).
            min_separation_px: spacing between drawn end markers on a 512 px frame (scaled to the
                image), kept by skipping candidates in the diversity order (`select_legible`);
                None or 0 draws `select_diverse` exactly (the paper's rule).
        """
        if not 1 <= num_paths <= len(PALETTE):
            raise ValueError(f"`num_paths` must be in [1, {len(PALETTE)}], got {num_paths}")
        if traj_perturb < 0:
            raise ValueError(f"`traj_perturb` must be >= 0, got {traj_perturb}")
        self.client, self.num_paths, self.camera = client, num_paths, camera
        self.traj_perturb, self.prompt_template = traj_perturb, prompt_template
        self.min_separation_px = min_separation_px or 0.0
        self._rng = np.random.default_rng(seed)

    def reseed(self, seed: int) -> None:
        """Re-seeds the noise generator from the episode seed (called at every ``reset(seed=...)``)."""
        self._rng = numpy_generator(seed, self.name)

    def _check(self, inp: VerifierInput) -> str | None:
        if inp.candidates is None or len(inp.candidates) == 0:
            return "no candidates"
        if inp.paths is None or len(inp.paths) != len(inp.candidates):
            return "no decoded paths for the candidates"
        if self.camera not in inp.images or self.camera not in inp.camera_params:
            return f"camera {self.camera!r} not in the input images/camera_params"
        return None

    async def averify(self, inp: VerifierInput) -> VerifierOutput:
        """Pick a candidate with the VLM; see the class docstring. Never raises for server/parse problems."""
        return await timed(self._verify(inp))

    async def _verify(self, inp: VerifierInput) -> VerifierOutput:
        problem = self._check(inp)
        if problem is not None:
            return abstain(self.name, "error", error=problem)
        idx = self.select(inp)
        image, leg = render_pivot_image(inp, idx, camera=self.camera, perturb_std=self.traj_perturb,
                                        rng=self._rng, with_legibility=True)
        leg["view"] = inp.meta.get("view")
        colours = path_colours(len(idx))
        prompt = build_pivot_prompt(
            inp.instruction, colours, camera=self.camera, template=self.prompt_template,
            scene=scene_note(inp, leg["named_in_frame"]),
        )
        out = await self._ask(inp, idx, colours, prompt, image)
        out.legibility = leg
        return out

    def select(self, inp: VerifierInput) -> np.ndarray:
        """The candidates to draw: `select_legible` in this verifier's view (see `min_separation_px`)."""
        n = min(self.num_paths, len(inp.candidates))
        if not self.min_separation_px:
            return select_diverse(inp.candidates, n)
        params = inp.camera_params[self.camera]
        size = min(inp.images[self.camera].shape[:2])
        ends = project_points(np.asarray(inp.paths, np.float64)[:, -1], params["intrinsic_cv"], params["extrinsic_cv"])
        return select_legible(inp.candidates, n, ends, min_separation_px=self.min_separation_px * size / 512.0)

    async def _ask(self, inp: VerifierInput, idx: np.ndarray, colours: list[str], prompt: str,
                   image: np.ndarray) -> VerifierOutput:
        reply = await ask_json(
            self.name, self.client, prompt, [image], pivot_schema(colours), image_sent=image
        )
        if reply.failure is not None:
            return reply.failure
        label = validate_choice(reply.data.get("chosen_trajectory"), [*colours, "none"])
        if label is None:
            error = f"invalid choice {reply.data.get('chosen_trajectory')!r}"
            return abstain(self.name, "failed", error=error, **reply.fields)
        if label == "none":
            return abstain(self.name, "abstain", **reply.fields)
        choice = int(idx[colours.index(label)])
        trajectory = np.asarray(inp.candidates[choice], dtype=np.float32).copy()
        return VerifierOutput(
            self.name,
            trajectory,
            choice=choice,
            choice_label=label,
            parse_status=reply.status,
            **reply.fields,
        )
