"""PivotVerifier: the VLM picks one of a few diverse base-policy trajectories drawn on the camera image.

The generator-conditioned verifier of the EVE paper (appendix "Verifier Ensemble Details"):

1. choose `num_paths` (5 in the paper) of the K candidate chunks that are maximally diverse under
   cosine distance (`select_diverse`);
2. project their decoded TCP paths (`VerifierInput.paths`, world frame) into the camera image
   (`project_points`, re-exported from `eve_gym.ops.projection`: pixel = K @ E @ [p, 1] / depth)
   and draw them as coloured polylines with an end marker (`draw_paths`);
   optional Gaussian noise (`traj_perturb`, metres) jitters the drawn points, never row 0;
3. ask the VLM for JSON `{"reasoning": str, "chosen_trajectory": colour | "none"}`;
4. answer with the chosen candidate chunk (`choice` = its index among the K), or abstain.

Colours: a fixed palette whose first n entries are used for n paths: red, orange, blue, cyan,
magenta, then green and yellow (so 3 paths are red, orange, blue; 5 are the paper's SimplerEnv set;
7 add green and yellow). The paper's 3-path MS-HAB prompt used red, green, blue; a prefix of one
palette keeps every colour's meaning the same when `num_paths` changes.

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
    ['red', 'orange', 'blue']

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

from eve_gym.ops.projection import project_points
from eve_gym.verifiers.base import VerifierInput, VerifierOutput, abstain, ask_json, timed
from eve_gym.verifiers.parsing import validate_choice

__all__ = [
    "PALETTE",
    "PivotVerifier",
    "build_pivot_prompt",
    "draw_paths",
    "path_colours",
    "pivot_schema",
    "project_points",
    "render_pivot_image",
    "select_diverse",
]

PALETTE: dict[str, tuple[int, int, int]] = {
    "red": (230, 25, 25),
    "orange": (255, 140, 0),
    "blue": (30, 80, 255),
    "cyan": (0, 220, 230),
    "magenta": (230, 0, 230),
    "green": (20, 200, 40),
    "yellow": (255, 230, 0),
}
_NUMBER_WORDS = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven"}


def path_colours(n: int) -> list[str]:
    """The first `n` colour names of `PALETTE` (1 <= n <= 7)."""
    if not 1 <= n <= len(PALETTE):
        raise ValueError(f"`n` must be in [1, {len(PALETTE)}], got {n}")
    return list(PALETTE)[:n]


def select_diverse(
    candidates: np.ndarray,
    n: int,
    *,
    seed_index: int | Literal["farthest_from_mean", "first"] = "farthest_from_mean",
) -> np.ndarray:
    """Greedy farthest-point selection of `n` chunks under cosine distance.

    1. Flatten each chunk to a vector x_k of length H*A; d(a, b) = 1 - cos(x_a, x_b)
       (a zero vector has cosine 0 with everything, so distance 1).
    2. Seed: "farthest_from_mean" (default) takes the candidate with the largest cosine distance
       to the mean chunk, an outlier that a mean-seeking policy would not show by itself; "first"
       takes index 0; an int takes that index. The paper does not give its seed rule.
    3. Repeat: add the candidate whose distance to its nearest selected one is largest.
    Every argmax is deterministic with ties to the lowest index (distances rounded to 1e-9).

    Args:
        candidates: (K, H, A) float chunks (any trailing shape; it is flattened).
        n: how many to select, 1 <= n <= K.
        seed_index: the seed rule, see step 2.

    Returns:
        (n,) int64 indices into the K candidates, in selection order.
    """
    x = np.asarray(candidates, dtype=np.float64).reshape(len(candidates), -1)
    k = len(x)
    if not 1 <= n <= k:
        raise ValueError(f"`n` must be in [1, K={k}], got {n}")
    unit = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    dist = np.round(1.0 - unit @ unit.T, 9)
    if seed_index == "farthest_from_mean":
        mean = x.mean(axis=0)
        mean_unit = mean / max(np.linalg.norm(mean), 1e-12)
        seed = int(np.argmax(np.round(1.0 - unit @ mean_unit, 9)))
    elif seed_index == "first":
        seed = 0
    elif isinstance(seed_index, (int, np.integer)) and 0 <= seed_index < k:
        seed = int(seed_index)
    else:
        raise ValueError(
            f"`seed_index` must be 'farthest_from_mean', 'first' or an index < {k}, got {seed_index!r}"
        )
    chosen = [seed]
    nearest = dist[seed].copy()
    for _ in range(n - 1):
        nearest[chosen] = -np.inf
        nxt = int(np.argmax(nearest))
        chosen.append(nxt)
        nearest = np.minimum(nearest, dist[nxt])
    return np.asarray(chosen, dtype=np.int64)


def _colour(c: str | tuple[int, int, int]) -> tuple[int, int, int]:
    return PALETTE[c] if isinstance(c, str) else tuple(int(v) for v in c)


def draw_paths(
    image: np.ndarray,
    paths_px: list[np.ndarray],
    colours: list[str | tuple[int, int, int]],
    *,
    end_markers: bool = True,
    orientations: list[np.ndarray | None] | None = None,
    start_marker: bool = True,
    thickness: int | None = None,
) -> np.ndarray:
    """Draw pixel paths as anti-aliased polylines with a marker at each path's end.

    Args:
        image: (H, W, 3) uint8 RGB; not modified.
        paths_px: per path a (P, 2) float array of (u, v) pixels; NaN points split the line.
        colours: per path a `PALETTE` name or an RGB tuple.
        end_markers: draw a filled dot with a white rim at the last finite point (the final
            gripper position).
        orientations: per path an optional (2,) image-plane direction of the gripper at the end,
            drawn as a short tick from the end marker.
        start_marker: draw a small white dot at the first finite point of the first path.
        thickness: line width in pixels; default scales with the image (2 px at 256 px).

    Returns:
        (H, W, 3) uint8 RGB copy with the overlay.
    """
    if len(colours) != len(paths_px):
        raise ValueError(f"`colours` must have one entry per path ({len(paths_px)}), got {len(colours)}")
    out = np.ascontiguousarray(image.copy())
    size = min(out.shape[:2])
    width = thickness or max(1, round(size / 128))
    radius = max(3, round(size / 55))
    for i, (path, colour) in enumerate(zip(paths_px, colours)):
        rgb = _colour(colour)
        pts = np.clip(np.asarray(path, dtype=np.float64), -4 * size, 5 * size)
        finite = np.isfinite(pts).all(axis=1)
        for segment in np.split(pts, np.flatnonzero(~finite)):
            segment = segment[np.isfinite(segment).all(axis=1)]
            if len(segment) >= 2:
                fixed = np.round(segment * 16).astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(out, [fixed], False, rgb, width, cv2.LINE_AA, shift=4)
        if not finite.any():
            continue
        end = tuple(int(v) for v in np.round(pts[finite][-1]))
        if orientations is not None and orientations[i] is not None:
            d = np.asarray(orientations[i], np.float64)
            tip = np.round(pts[finite][-1] + 2.5 * radius * d / max(np.linalg.norm(d), 1e-9)).astype(int)
            cv2.line(out, end, tuple(int(v) for v in tip), rgb, width + 1, cv2.LINE_AA)
        if end_markers:
            cv2.circle(out, end, radius + 1, (255, 255, 255), -1, cv2.LINE_AA)
            cv2.circle(out, end, radius, rgb, -1, cv2.LINE_AA)
        if start_marker and i == 0:
            cv2.circle(
                out,
                tuple(int(v) for v in np.round(pts[finite][0])),
                max(2, radius // 2),
                (255, 255, 255),
                -1,
                cv2.LINE_AA,
            )
    return out


def render_pivot_image(
    inp: VerifierInput,
    idx: np.ndarray | list[int],
    *,
    camera: str = "base_camera",
    perturb_std: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Draw `inp.paths[idx]` on `inp.images[camera]` in `path_colours(len(idx))`.

    Args:
        inp: needs `images[camera]`, `camera_params[camera]` and `paths` (K, P, 3).
        idx: candidate indices to draw, in colour order.
        camera: which camera to draw on.
        perturb_std: std (metres) of Gaussian noise added to every path point except row 0.
        rng: noise source (required when `perturb_std` > 0).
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
    pixels = [project_points(p, params["intrinsic_cv"], params["extrinsic_cv"]) for p in paths]
    return draw_paths(inp.images[camera], pixels, path_colours(len(pixels)))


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
    instruction: str, colours: list[str], *, camera: str = "base_camera", template: str | None = None
) -> str:
    """Fill the Pivot template (`prompts/pivot.txt`, `string.Template` syntax) for these colours."""
    options = [*colours, "none"]
    return Template(template or _load_template()).substitute(
        instruction=instruction.strip(),
        camera=camera,
        count=_NUMBER_WORDS.get(len(colours), str(len(colours))),
        colour_names=", ".join(colours[:-1]) + f" and {colours[-1]}" if len(colours) > 1 else colours[0],
        choice_lines="\n".join(f'- "{c}": follow the {c} path.' for c in colours),
        options=", ".join(f'"{o}"' for o in options),
        schema=json.dumps(pivot_schema(colours)),
        example=colours[0],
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

    def __init__(
        self,
        client: Any,
        *,
        num_paths: int = 5,
        camera: str = "base_camera",
        traj_perturb: float = 0.0,
        seed: int = 0,
        prompt_template: str | None = None,
    ) -> None:
        """Configure the verifier (no request is made here).

        Args:
            client: a `VLMClient` (anything with `achat(prompt, images, json_schema)`).
            num_paths: paths drawn, 1-7; the paper uses 5 (its ablation: 5 beats 3).
            camera: the camera whose image is annotated; pick the one that sees the gripper.
            traj_perturb: std in metres of noise on drawn points (paper: 0.01 SimplerEnv).
            seed: seeds the perturbation noise, so runs replay.
            prompt_template: replaces `prompts/pivot.txt` (same `$` placeholders).
        """
        if not 1 <= num_paths <= len(PALETTE):
            raise ValueError(f"`num_paths` must be in [1, {len(PALETTE)}], got {num_paths}")
        if traj_perturb < 0:
            raise ValueError(f"`traj_perturb` must be >= 0, got {traj_perturb}")
        self.client, self.num_paths, self.camera = client, num_paths, camera
        self.traj_perturb, self.prompt_template = traj_perturb, prompt_template
        self._rng = np.random.default_rng(seed)

    def reseed(self, seed: int) -> None:
        """Re-seeds the noise generator from the episode seed (called at every ``reset(seed=...)``)."""
        from eve_gym.seeding import numpy_generator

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
        idx = select_diverse(inp.candidates, min(self.num_paths, len(inp.candidates)))
        image = render_pivot_image(inp, idx, camera=self.camera, perturb_std=self.traj_perturb, rng=self._rng)
        colours = path_colours(len(idx))
        prompt = build_pivot_prompt(
            inp.instruction, colours, camera=self.camera, template=self.prompt_template
        )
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
