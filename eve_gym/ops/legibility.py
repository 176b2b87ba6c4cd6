"""What a prompt image carries: framing a verifier view, and measuring the candidates drawn on it.

Pure numpy, no simulator. Two groups:

* **Framing** (:func:`crop_intrinsic`, :func:`choose_framing`): the sensor camera's own pose with
  its intrinsics zoomed and re-centred onto the points that matter (the gripper, the candidate
  paths, the objects and goal the prompt names), a crop of a fine render. The pose is the
  sensor's, so "left", "right" and "into the scene" are what the sensor camera sees, and every
  direction that reads the extrinsic (primitives, the oracle) is unchanged.
  (:func:`look_at_extrinsic` and :func:`fit_focal` turn a camera instead.)
* **Legibility** (:func:`legibility`): per drawn path its length in pixels and the fraction of its
  points inside the frame and not behind the rendered scene (depth test); the smallest distance
  between two paths' end markers, and between two whole paths (time-aligned, the largest gap the
  two plans ever reach); whether every named object and goal projects inside the frame.

Example:
    >>> import numpy as np
    >>> E = look_at_extrinsic(np.array([0.0, 0.0, 1.0]), np.zeros(3))  # straight down from 1 m
    >>> np.round(E @ np.r_[0.1, 0.0, 0.0, 1.0], 6).tolist()  # world +x is image-up (-y) seen from above
    [0.0, -0.1, 1.0]
    >>> float(fit_focal(np.array([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0]]), E, size=512, margin=0.1))
    2048.0
    >>> px = [np.array([[0.0, 0.0], [30.0, 0.0]]), np.array([[0.0, 0.0], [0.0, 40.0]])]
    >>> leg = legibility(px, size=(64, 64))
    >>> leg["min_end_separation_px"], leg["path_length_px"]
    (50.0, [30.0, 40.0])
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from eve_gym.ops.camera import project_points

__all__ = [
    "SEPARATION_GOAL_PX",
    "choose_framing",
    "crop_intrinsic",
    "end_points",
    "fit_focal",
    "legibility",
    "look_at_extrinsic",
    "path_length_px",
    "summarize_legibility",
    "visible_fraction",
]

SEPARATION_GOAL_PX = 20.0
"""Two drawn candidates count as told apart when their end markers are at least this far apart
(on a 512 x 512 frame; scaled with the frame's shorter side for other sizes)."""


def look_at_extrinsic(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """(3, 4) OpenCV world->camera matrix of a camera at ``eye`` looking at ``target``.

    OpenCV axes: z along the view, x image-right, y image-down. ``up`` (default world +z) fixes
    the roll: image-up is as close to it as the view allows (world +x when looking straight down).
    """
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    z = target - eye
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise ValueError(f"`target` must differ from `eye`, got both {eye.tolist()}")
    z = z / n
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking along `up`: take world +x as image-up
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])
    return np.hstack([rot, (-rot @ eye)[:, None]])


def fit_focal(points: np.ndarray, extrinsic_cv: np.ndarray, *, size: int, margin: float = 0.12) -> float:
    """Focal length (px) at which ``points`` (N, 3) fill a centred ``size`` x ``size`` frame.

    With the principal point at the centre, a point at camera coordinates (x, y, z) lands
    f * max(|x|, |y|) / z pixels from the centre; the largest such ratio over the points is set to
    (1 - 2 * margin) * size / 2. Points at depth <= 0 are ignored.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    cam = pts @ np.asarray(extrinsic_cv, np.float64)[:, :3].T + np.asarray(extrinsic_cv, np.float64)[:, 3]
    front = cam[:, 2] > 1e-6
    if not front.any():
        raise ValueError("`points` are all behind the camera")
    ratio = np.abs(cam[front, :2] / cam[front, 2:3]).max()
    return float((1.0 - 2.0 * margin) * size / 2.0 / max(ratio, 1e-9))


def crop_intrinsic(
    focus: np.ndarray, extrinsic_cv: np.ndarray, intrinsic_cv: np.ndarray, *, size: int, margin: float = 0.12,
    max_zoom: float = 20.0,
) -> tuple[np.ndarray, float]:
    """(K' (3, 3), zoom): the camera's intrinsics zoomed and re-centred onto the points ``focus`` (N, 3).

    The extrinsic stays the sensor's (same eye, same axes: "left" and "into the scene" do not
    change), so the view is a crop of an arbitrarily fine render of the sensor image. The focal
    length is set so the points' bounding box in normalised image coordinates fills the frame less
    ``margin`` per side (clipped to [1, ``max_zoom``] times the sensor's), and the principal point
    so that the box is centred.

    Example:
        >>> E = np.hstack([np.eye(3), [[0.0], [0.0], [1.0]]])  # camera 1 m behind the origin
        >>> K, zoom = crop_intrinsic(np.array([[0.1, 0.0, 0.0], [0.2, 0.1, 0.0]]), E,
        ...                          np.array([[100.0, 0, 64], [0, 100.0, 64], [0, 0, 1]]), size=128, margin=0.0)
        >>> K.round(1).tolist(), zoom
        ([[1280.0, 0.0, -128.0], [0.0, 1280.0, 0.0], [0.0, 0.0, 1.0]], 12.8)
    """
    pts = np.asarray(focus, np.float64).reshape(-1, 3)
    e = np.asarray(extrinsic_cv, np.float64)
    cam = pts @ e[:, :3].T + e[:, 3]
    cam = cam[np.isfinite(cam).all(axis=1) & (cam[:, 2] > 1e-6)]
    k0 = np.asarray(intrinsic_cv, np.float64)
    if not len(cam):
        return k0.copy(), 1.0
    uv = cam[:, :2] / cam[:, 2:3]
    lo, hi = uv.min(0), uv.max(0)
    span = max(float((hi - lo).max()), 1e-9)
    f = float(np.clip((1.0 - 2.0 * margin) * size / span, k0[0, 0], max_zoom * k0[0, 0]))
    k = k0.copy()
    k[0, 0], k[1, 1] = f, f * k0[1, 1] / k0[0, 0]
    centre = (lo + hi) / 2
    k[0, 2], k[1, 2] = size / 2.0 - k[0, 0] * centre[0], size / 2.0 - k[1, 1] * centre[1]
    return k, f / k0[0, 0]


def choose_framing(
    extrinsic_cv: np.ndarray,
    intrinsic_cv: np.ndarray,
    drawn_paths: np.ndarray,
    levels: Sequence[tuple[str, np.ndarray]],
    *,
    size: int,
    margin: float = 0.12,
    max_zoom: float = 20.0,
    select: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[str, np.ndarray, float | None]:
    """The widest framing under which the drawn candidates stay told apart.

    Tries ``levels`` in order (name, focus points (N, 3)), widest first (e.g. gripper, paths,
    object and goal; then without the goal; then the gripper and paths alone), and returns the
    first whose smallest end-marker separation reaches :data:`SEPARATION_GOAL_PX` (scaled to
    ``size``), else the one with the largest separation: (name, focus, predicted separation px).

    Args:
        extrinsic_cv: (3, 4) the sensor's E (kept).
        intrinsic_cv: (3, 3) the sensor's K (see :func:`crop_intrinsic`).
        drawn_paths: (N, P, 3) world paths that will be drawn, or with ``select`` all (K, P, 3)
            candidates' paths.
        levels: candidate framings.
        select: K' (3, 3) -> indices of the paths drawn under that framing (when the choice of
            paths depends on the view, as `PivotVerifier`'s spacing rule does).
    """
    goal = SEPARATION_GOAL_PX * size / 512.0
    best: tuple[str, np.ndarray, float | None] | None = None
    for name, focus in levels:
        k, _ = crop_intrinsic(focus, extrinsic_cv, intrinsic_cv, size=size, margin=margin, max_zoom=max_zoom)
        paths = drawn_paths if select is None else np.asarray(drawn_paths)[select(k)]
        px = [project_points(np.asarray(p, np.float64), k, extrinsic_cv) for p in paths]
        sep = legibility(px, size=(size, size))["min_end_separation_px"]
        if sep is None or sep >= goal:
            return name, focus, sep
        if best is None or (best[2] is not None and sep > best[2]):
            best = (name, focus, sep)
    if best is None:
        raise ValueError("`levels` must hold at least one framing")
    return best


def path_length_px(path_px: np.ndarray) -> float:
    """Summed length of the finite segments of a (P, 2) pixel path."""
    p = np.asarray(path_px, np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return float(np.nansum(seg))


def _inside(px: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    h, w = size
    px = np.asarray(px, np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(px).all(-1) & (px[..., 0] >= 0) & (px[..., 0] < w) & (px[..., 1] >= 0) & (px[..., 1] < h)


def visible_fraction(
    path_px: np.ndarray,
    size: tuple[int, int],
    *,
    point_depth: np.ndarray | None = None,
    depth_image: np.ndarray | None = None,
    tolerance_m: float = 0.02,
) -> tuple[float, float]:
    """(fraction inside the frame, fraction inside and not occluded) of a path's points.

    A point is occluded when the rendered depth at its pixel is nearer than the point by more than
    ``tolerance_m`` (the TCP sits between the fingers, so the gripper itself must not count).
    Without depth, the second value equals the first.
    """
    inside = _inside(path_px, size)
    frac_in = float(inside.mean()) if len(inside) else 0.0
    if point_depth is None or depth_image is None:
        return frac_in, frac_in
    px = np.asarray(path_px, np.float64)
    visible = np.zeros(len(px), bool)
    for i in np.flatnonzero(inside):
        u, v = int(px[i, 0]), int(px[i, 1])
        d = float(depth_image[v, u])
        visible[i] = (not np.isfinite(d)) or d <= 0 or point_depth[i] <= d + tolerance_m
    return frac_in, float(visible.mean()) if len(visible) else 0.0


def end_points(paths_px: Sequence[np.ndarray]) -> np.ndarray:
    """(N, 2) last finite point of each path (NaN where a path has none)."""
    out = np.full((len(paths_px), 2), np.nan)
    for i, p in enumerate(paths_px):
        p = np.asarray(p, np.float64)
        finite = np.isfinite(p).all(axis=1)
        if finite.any():
            out[i] = p[finite][-1]
    return out


def _min_pairwise(values: np.ndarray) -> float | None:
    n = len(values)
    if n < 2:
        return None
    return float(np.nanmin([values[i, j] for i in range(n) for j in range(i + 1, n)]))


def legibility(
    paths_px: Sequence[np.ndarray],
    *,
    size: tuple[int, int],
    point_depths: Sequence[np.ndarray] | None = None,
    depth_image: np.ndarray | None = None,
    named_px: Mapping[str, np.ndarray] | None = None,
    tolerance_m: float = 0.02,
) -> dict[str, Any]:
    """Measures what a prompt image shows of its drawn candidates and named objects.

    Args:
        paths_px: per drawn candidate a (P, 2) pixel path (time-aligned: row t of every path is
            the same time step); NaN rows are points behind the camera.
        size: (height, width) of the frame.
        point_depths: per path (P,) camera depth (metres) of each point, for the occlusion test.
        depth_image: (H, W) rendered camera depth in metres (0 or inf: nothing rendered there).
        named_px: name -> (2,) pixel of each object or goal the prompt names.
        tolerance_m: occlusion tolerance (see :func:`visible_fraction`).

    Returns:
        A JSON-ready dict: ``frame`` [h, w]; ``num_paths``; ``path_length_px`` per path;
        ``min_path_length_px``; ``end_px`` per path; ``min_end_separation_px`` (None for < 2
        paths); ``min_path_separation_px`` (over pairs, the largest time-aligned gap between the
        two paths; the smallest such value); ``in_frame`` and ``visible`` per path (fractions);
        ``min_visible``; ``named_in_frame`` name -> bool; ``all_named_in_frame``;
        ``separation_goal_px`` (:data:`SEPARATION_GOAL_PX` scaled to the frame) and
        ``separation_ok`` (min end separation >= it).
    """
    h, w = int(size[0]), int(size[1])
    paths = [np.asarray(p, np.float64).reshape(-1, 2) for p in paths_px]
    ends = end_points(paths)
    n = len(paths)
    end_d = np.linalg.norm(ends[:, None] - ends[None], axis=-1) if n else np.zeros((0, 0))
    gaps = np.full((n, n), np.nan)
    for i in range(n):
        for j in range(i + 1, n):
            m = min(len(paths[i]), len(paths[j]))
            d = np.linalg.norm(paths[i][:m] - paths[j][:m], axis=1)
            gaps[i, j] = gaps[j, i] = np.nanmax(d) if np.isfinite(d).any() else np.nan
    fracs = [
        visible_fraction(p, (h, w), point_depth=None if point_depths is None else point_depths[i],
                         depth_image=depth_image, tolerance_m=tolerance_m)
        for i, p in enumerate(paths)
    ]
    named = {k: bool(_inside(np.asarray(v, np.float64).reshape(1, 2), (h, w))[0]) for k, v in (named_px or {}).items()}
    goal = SEPARATION_GOAL_PX * min(h, w) / 512.0
    min_end = _min_pairwise(end_d)
    lengths = [round(path_length_px(p), 2) for p in paths]
    return {
        "frame": [h, w],
        "num_paths": n,
        "path_length_px": lengths,
        "min_path_length_px": min(lengths) if lengths else None,
        "end_px": [[round(float(v), 2) for v in e] for e in ends],
        "min_end_separation_px": None if min_end is None else round(min_end, 2),
        "min_path_separation_px": None if n < 2 else round(_min_pairwise(gaps), 2),
        "in_frame": [round(f[0], 4) for f in fracs],
        "visible": [round(f[1], 4) for f in fracs],
        "min_visible": min((f[1] for f in fracs), default=None),
        "named_in_frame": named,
        "all_named_in_frame": all(named.values()) if named else None,
        "separation_goal_px": goal,
        "separation_ok": None if min_end is None else bool(min_end >= goal),
    }


def summarize_legibility(entries: Sequence[Mapping[str, Any] | None]) -> dict[str, Any]:
    """Mean / min of the per-call legibility dicts of one arm (None entries: calls with none).

    Returns ``calls`` (with legibility), ``mean_/min_min_end_separation_px``,
    ``mean_/min_min_path_separation_px``, ``mean_min_path_length_px``, ``mean_min_visible``,
    ``frac_separation_ok`` (fraction of calls with min end separation >= the goal) and
    ``frac_all_named_in_frame``.

    Example:
        >>> summarize_legibility([{"min_end_separation_px": 10.0, "separation_ok": False},
        ...                       {"min_end_separation_px": 30.0, "separation_ok": True}, None])["frac_separation_ok"]
        0.5
    """
    rows = [e for e in entries if e]

    def stat(key: str, fn) -> float | None:
        vals = [float(r[key]) for r in rows if r.get(key) is not None]
        return round(float(fn(vals)), 3) if vals else None

    def frac(key: str) -> float | None:
        vals = [bool(r[key]) for r in rows if r.get(key) is not None]
        return round(float(np.mean(vals)), 4) if vals else None

    return {
        "calls": len(rows),
        "mean_min_end_separation_px": stat("min_end_separation_px", np.mean),
        "min_min_end_separation_px": stat("min_end_separation_px", np.min),
        "mean_min_path_separation_px": stat("min_path_separation_px", np.mean),
        "min_min_path_separation_px": stat("min_path_separation_px", np.min),
        "mean_min_path_length_px": stat("min_path_length_px", np.mean),
        "mean_min_visible": stat("min_visible", np.mean),
        "frac_separation_ok": frac("separation_ok"),
        "frac_all_named_in_frame": frac("all_named_in_frame"),
    }
