"""Visual variants of the SimplerEnv-style tasks (:mod:`eve_gym.tasks.simpler_scene`): what the cameras see only.

Visual variants (``visual_variants={...}``, shift tokens of :mod:`eve_gym.tasks.shifts`): each
changes only what the cameras see (render materials, lights, camera poses, visual-only actors);
never a collision shape, a mass or a pose of anything that collides. Drawn at every reset from a
generator seeded by the episode seed (the task's own draws are untouched), so the same seed gives
the same variant in every arm:

* ``light<s>``: both directional lights and the ambient scaled by 1 + s U(-0.6, 0.6) and tinted
  by 1 + s U(-0.15, 0.15) per channel; the key light turned by s U(-pi, pi) about z and by
  s U(-0.4, 0.4) rad in elevation.
* ``tabletex<s>``: the table top's texture replaced: its wood colour blended toward a random colour
  by s, with stripes of random angle and frequency and contrast 0.5 s.
* ``bg<s>``: the back wall's and the floor's colours blended toward random saturated colours by s.
* ``distract<n>``: n (<= 4) visual-only shapes (box, ball, cylinder, capsule) of random colour on
  the table, >= 8 cm from the source and the target's rim.
* ``pcam<s>``: the camera mount (policy and verifier camera together) moved by N(0, s) m per axis
  and turned N(0, s) rad about a random axis.
"""

from __future__ import annotations

import colorsys
from typing import Any

import numpy as np
import sapien

__all__ = ["MAX_DISTRACTORS", "VISUAL_KINDS", "VisualVariants", "check_variants"]

VISUAL_KINDS = ("light", "tabletex", "bg", "distract", "pcam")
"""Keys of ``visual_variants`` (shift tokens ``light<s>``, ``tabletex<s>``, ``bg<s>``, ``distract<n>``,
``pcam<s>``)."""
MAX_DISTRACTORS = 4
_PARK = (0.0, 0.0, -20.0)  # distractors not in use wait out of every view
_NOMINAL_WALL, _NOMINAL_FLOOR = (0.62, 0.64, 0.66, 1.0), (0.30, 0.30, 0.32, 1.0)
_KEY_LIGHT, _FILL_LIGHT, _AMBIENT = (1.0, 1.0, -1.0), (0.0, 0.0, -1.0), 0.3


def _rgba(c) -> list[float]:
    c = [float(x) for x in c]
    return c + [1.0] * (4 - len(c))


def _visual_actor(scene, name: str, shape: str, size: float, color) -> Any:
    b = scene.create_actor_builder()
    mat = sapien.render.RenderMaterial(base_color=_rgba(color))
    if shape == "box":
        b.add_box_visual(half_size=[size, size * 0.7, size], material=mat)
    elif shape == "ball":
        b.add_sphere_visual(radius=size, material=mat)
    elif shape == "cylinder":
        b.add_cylinder_visual(
            radius=size * 0.7, half_length=size * 1.2, material=mat, pose=sapien.Pose(q=[0.7071068, 0, 0.7071068, 0])
        )
    else:
        b.add_capsule_visual(radius=size * 0.6, half_length=size, material=mat)
    b.initial_pose = sapien.Pose(p=list(_PARK))
    return b.build_kinematic(name=name)


def _shape_materials(actor) -> list:
    out = []
    for obj in actor._objs:
        body = obj.find_component_by_type(sapien.render.RenderBodyComponent)
        for shape in body.render_shapes:
            out.extend(part.material for part in shape.parts)
    return out


def _quat_from_x(direction: np.ndarray) -> np.ndarray:
    return np.asarray(sapien.math.shortest_rotation([1, 0, 0], direction.astype(np.float32)), np.float64)


def _vivid(rng: np.random.Generator) -> np.ndarray:
    """A random saturated colour (uniform hue), so a background variant never looks like the grey nominal."""
    return np.array(colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(0.6, 1.0), rng.uniform(0.35, 0.95)))


def _stripes(rng: np.random.Generator, base: np.ndarray, contrast: float, size: int = 64) -> np.ndarray:
    """(size, size, 4) uint8 RGBA: ``base`` colour with stripes at a random angle and frequency."""
    angle, freq = rng.uniform(0, np.pi), rng.uniform(3.0, 12.0)
    u, v = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    wave = np.sin(2 * np.pi * freq * (u * np.cos(angle) + v * np.sin(angle)) / size)
    img = base[None, None, :3] * (1.0 + contrast * wave[..., None])
    rgba = np.concatenate([np.clip(img, 0, 1), np.ones((size, size, 1))], -1)
    return (rgba * 255).astype(np.uint8)


def check_variants(v: dict) -> dict:
    out = {}
    for k, s in dict(v).items():
        if k not in VISUAL_KINDS:
            raise ValueError(f"visual_variants: unknown kind {k!r}; known: {list(VISUAL_KINDS)}")
        s = float(s)
        if not np.isfinite(s) or s < 0:
            raise ValueError(f"visual_variants[{k!r}] must be finite and >= 0, got {s!r}")
        if k in ("tabletex", "bg") and s > 1:
            raise ValueError(f"visual_variants[{k!r}] is a blend strength in [0, 1], got {s!r}")
        if k == "distract" and (s != int(s) or s > MAX_DISTRACTORS):
            raise ValueError(f"visual_variants['distract'] must be an integer in [0, {MAX_DISTRACTORS}], got {s!r}")
        out[k] = s
    return out


class VisualVariants:
    """The variant draws of :class:`eve_gym.tasks.simpler_scene.SimplerTabletopEnv` (a mixin of its ManiSkill env).

    Reads the env's ``visual_variants``, ``_episode_seed``, ``scene``, ``table_scene``, ``back_wall``,
    ``distractors``, ``_layout`` and ``target_xy_radius``; the camera-mount variant (``pcam``) is the env's
    own ``_move_cameras`` (it knows its cameras).
    """

    def _variant_rng(self) -> np.random.Generator:
        seed = int(np.asarray(self._episode_seed).ravel()[0])
        return np.random.default_rng([seed, 0x51A7])

    def _apply_visual_variants(self) -> None:
        v = self.visual_variants
        if not v:
            return
        rng = self._variant_rng()  # one generator, kinds drawn in a fixed order
        if "light" in v:
            self._vary_lights(rng, v["light"])
        if "tabletex" in v:
            self._vary_table(rng, v["tabletex"])
        if "bg" in v:
            self._vary_background(rng, v["bg"])
        if "distract" in v:
            self._place_distractors(rng, int(v["distract"]))
        if "pcam" in v:
            self._move_cameras(rng, v["pcam"])

    def _vary_lights(self, rng, s: float) -> None:
        scale = max(0.05, 1.0 + s * rng.uniform(-0.6, 0.6))
        tint = 1.0 + s * rng.uniform(-0.15, 0.15, size=3)
        turn, tilt = s * rng.uniform(-np.pi, np.pi), s * rng.uniform(-0.4, 0.4)
        key = np.asarray(_KEY_LIGHT, np.float64)
        az, el = np.arctan2(key[1], key[0]) + turn, np.arctan2(key[2], np.linalg.norm(key[:2])) + tilt
        el = float(np.clip(el, -1.45, -0.15))
        key_dir = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        for sub in self.scene.sub_scenes:
            sub.render_system.ambient_light = [float(_AMBIENT * scale)] * 3
            lights = [
                c
                for e in sub.entities
                for c in e.components
                if isinstance(c, sapien.render.RenderDirectionalLightComponent)
            ]
            for i, light in enumerate(lights):
                light.color = (np.ones(3) * scale * tint).astype(np.float32).tolist()
                if i == 0:
                    # NOTE: entity_pose, what the deprecated component .pose meant (sapien 3.0 warns on .pose)
                    light.entity_pose = sapien.Pose(light.entity_pose.p, _quat_from_x(key_dir))

    def _vary_table(self, rng, s: float) -> None:
        textured = [m for m in _shape_materials(self.table_scene.table) if m.base_color_texture is not None]
        wood = np.array([0.55, 0.42, 0.30])
        base = (1 - s) * wood + s * _vivid(rng)
        tex = sapien.render.RenderTexture2D(_stripes(rng, base, 0.5 * s), "R8G8B8A8Unorm", srgb=True)
        for m in textured:
            m.base_color_texture = tex

    def _vary_background(self, rng, s: float) -> None:
        for actor, nominal in ((self.back_wall, _NOMINAL_WALL), (self.table_scene.ground, _NOMINAL_FLOOR)):
            color = (1 - s) * np.asarray(nominal[:3]) + s * _vivid(rng)
            for m in _shape_materials(actor):
                m.base_color = _rgba(color)
                if actor is self.table_scene.ground:
                    m.base_color_texture = None

    def _place_distractors(self, rng, n: int) -> None:
        src, tgt = self._layout
        placed: list[np.ndarray] = []
        for i, actor in enumerate(self.distractors):
            if i >= n:
                actor.set_pose(sapien.Pose(p=list(_PARK)))
                continue
            for _ in range(50):  # rejection: away from the source, the target and each other
                xy = np.array([rng.uniform(-0.2, 0.15), rng.uniform(-0.3, 0.3)])
                far = [np.linalg.norm(xy - src[0]), np.linalg.norm(xy - tgt[0]) - self.target_xy_radius]
                far += [np.linalg.norm(xy - q) for q in placed]
                if min(far) >= 0.08:
                    break
            placed.append(xy)
            yaw = rng.uniform(-np.pi, np.pi)
            actor.set_pose(
                sapien.Pose(p=[float(xy[0]), float(xy[1]), 0.025], q=[np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
            )
            for m in _shape_materials(actor):
                m.base_color = _rgba(rng.uniform(0.05, 0.95, size=3))
