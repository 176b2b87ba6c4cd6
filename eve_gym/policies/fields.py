"""Named observation fields on the wire: what a policy server declares it reads, and how both ends build them.

A policy served the way openpi serves pi0 reads named fields, not one flat vector: camera images
(``observation/image``, ``observation/wrist_image``: H x W x 3 uint8), a state vector
(``observation/state``) and the instruction (``prompt``). The server lists them in its metadata under
``eve/inputs`` (:data:`eve_gym.policies.wire.META_INPUTS`), one map per key::

    {"observation/image": {"type": "image", "shape": [224, 224, 3], "frames": null, "camera": "policy_camera"},
     "observation/state": {"type": "state", "shape": [25], "frames": null},
     "prompt": {"type": "prompt"}}

``frames``: the O-frame history (an axis of the last n frames before H, W, 3 or P), or null for the
latest frame only, without that axis (openpi's LIBERO request). ``camera``: the env camera the image
comes from; absent, ``observation/image`` (and LeRobot's ``observation.image``) mean the env's policy
camera and ``observation/images/<camera>`` (``observation.images.<camera>``) name one.

The client (:class:`~eve_gym.policies.remote.RemoteChunkPolicy`) builds each request from the declared
keys out of the stack's flat history (B, O, D) and the env's :class:`EnvFields` (its observation layout
and instruction): images are the env camera's uint8 frames, resized with padding to the declared size
as openpi's ``image_tools.resize_with_pad`` does; the state is the non-image part of the observation
(the proprioception of a ``...Pixels-v1`` task, the whole state vector of a state task); ``prompt`` is
the task's instruction. :func:`check_inputs` refuses, in one line naming the key, a declaration the env
cannot give; ``eve-eval`` runs it before the first episode (``eve_gym.eval.preflight``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from eve_gym.pixels import PixelLayout
from eve_gym.policies.configuration import load_config
from eve_gym.policies.factory import CHECKPOINT_DIR, DEFAULTS
from eve_gym.tasks.registry import get_task
from eve_gym.tasks.simpler_ids import PIXEL_IDS, POLICY_CAMERA, POLICY_IMAGE_SIZE

__all__ = [
    "EnvFields",
    "InputSpec",
    "MAX_IMAGE_SIDE",
    "build_fields",
    "check_inputs",
    "env_fields",
    "flat_from_fields",
    "parse_inputs",
    "pixel_inputs",
    "resize_with_pad",
    "state_inputs",
    "task_fields",
    "validate_fields",
]

IMAGE, STATE, PROMPT = "image", "state", "prompt"
#: the largest image side a server may ask for (a bigger one is refused, not rendered).
MAX_IMAGE_SIDE = 1024
_CAMERA_KEY = re.compile(r"^observation[./]images[./](?P<camera>[A-Za-z0-9_\-]+)$")
_PRIMARY_KEYS = ("observation/image", "observation.image")


@dataclass(frozen=True)
class InputSpec:
    """One declared observation field.

    Attributes:
        key: the request key, e.g. ``"observation/image"``.
        type: ``"image"``, ``"state"`` or ``"prompt"``.
        shape: (H, W, 3) of an image, (P,) of the state, () of the prompt.
        frames: the last n frames along an axis before ``shape``, or None: the latest frame, no axis.
        camera: an image's env camera; None: the env's policy camera (see :func:`camera_of`).
    """

    key: str
    type: str
    shape: tuple[int, ...] = ()
    frames: int | None = None
    camera: str | None = None

    def to_dict(self) -> dict:
        d: dict = {"type": self.type}
        if self.type != PROMPT:
            d.update(shape=list(self.shape), frames=self.frames, dtype="uint8" if self.type == IMAGE else "float32")
        if self.camera is not None:
            d["camera"] = self.camera
        return d

    def value_shape(self, batch: int | None) -> tuple[int, ...]:
        """The array shape this field has in a request of ``batch`` envs (None: plain infer, unbatched)."""
        lead = () if batch is None else (batch,)
        return lead + (() if self.frames is None else (self.frames,)) + tuple(self.shape)


@dataclass(frozen=True)
class EnvFields:
    """What an env can put in a request.

    Attributes:
        obs_dim: D of the flat observation the stack keeps.
        layout: a :class:`~eve_gym.pixels.PixelLayout` (a ``...Pixels-v1`` task), or None (state).
        instruction: the task's language instruction, or None.
    """

    obs_dim: int | None
    layout: object | None = None
    instruction: str | None = None

    @property
    def state_dim(self) -> int | None:
        return self.layout.proprio_dim if self.layout is not None else self.obs_dim

    @property
    def cameras(self) -> dict[str, tuple[int, int]]:
        if self.layout is None:
            return {}
        h, w, _ = self.layout.image_shape
        return {self.layout.camera: (h, w)}


def _bad(key: str, msg: str) -> ValueError:
    return ValueError(f"declared input {key!r}: {msg}")


def parse_inputs(declared) -> dict[str, InputSpec]:
    """The ``eve/inputs`` map of a server's metadata as :class:`InputSpec` s; ValueError names a bad key.

    Example:
        >>> parse_inputs({"prompt": {"type": "prompt"}, "observation/state": {"type": "state", "shape": [25]}})
        {'prompt': InputSpec(key='prompt', type='prompt', shape=(), frames=None, camera=None), \
'observation/state': InputSpec(key='observation/state', type='state', shape=(25,), frames=None, camera=None)}
    """
    if not isinstance(declared, dict) or not declared:
        raise ValueError(f"'eve/inputs' must be a non-empty map of keys to field maps, got {declared!r}")
    out = {}
    for key, d in declared.items():
        if not isinstance(key, str) or not isinstance(d, dict):
            raise _bad(str(key), f"must map a string to a field map, got {d!r}")
        kind = d.get("type")
        if kind not in (IMAGE, STATE, PROMPT):
            raise _bad(key, f"'type' must be 'image', 'state' or 'prompt', got {kind!r}")
        frames = d.get("frames")
        if frames is not None and (isinstance(frames, bool) or not isinstance(frames, int) or frames < 1):
            raise _bad(key, f"'frames' must be an int >= 1 or nil, got {frames!r}")
        shape = d.get("shape", [])
        if not isinstance(shape, (list, tuple)) or not all(
            isinstance(s, int) and not isinstance(s, bool) for s in shape
        ):
            raise _bad(key, f"'shape' must be a list of ints, got {shape!r}")
        shape = tuple(int(s) for s in shape)
        if kind == IMAGE and (len(shape) != 3 or shape[2] != 3):
            raise _bad(key, f"an image must be H x W x 3, got shape {list(shape)}")
        if kind == STATE and (len(shape) != 1 or shape[0] < 1):
            raise _bad(key, f"a state must have shape [P], got {list(shape)}")
        camera = d.get("camera")
        if camera is not None and not isinstance(camera, str):
            raise _bad(key, f"'camera' must be a string, got {camera!r}")
        out[key] = InputSpec(key, kind, shape if kind != PROMPT else (), frames if kind != PROMPT else None, camera)
    return out


def camera_of(spec: InputSpec, env: EnvFields) -> str | None:
    """The env camera an image field reads: its ``camera``, the camera its key names, or the policy camera."""
    if spec.camera is not None:
        return spec.camera
    m = _CAMERA_KEY.match(spec.key)
    if m:
        return m.group("camera")
    if spec.key in _PRIMARY_KEYS and env.layout is not None:
        return env.layout.camera
    return None


def check_inputs(inputs: dict[str, InputSpec], env: EnvFields, n_obs_steps: int) -> None:
    """Raises ValueError, one line naming the key, for a declared field ``env`` cannot give.

    Example:
        >>> from eve_gym.pixels import PixelLayout
        >>> env = EnvFields(25 + 64 * 64 * 3, PixelLayout(25, (64, 64, 3)), "put the red cube on the plate")
        >>> check_inputs(parse_inputs({"observation/wrist_image": {"type": "image", "shape": [224, 224, 3]}}), env, 2)
        Traceback (most recent call last):
        ...
        ValueError: declared input 'observation/wrist_image': the env has no such camera (it renders policy_camera)
    """
    for key, spec in inputs.items():
        if spec.frames is not None and spec.frames > n_obs_steps:
            raise _bad(key, f"asks for {spec.frames} frames; the policy's history holds n_obs_steps = {n_obs_steps}")
        if spec.type == IMAGE:
            cam = camera_of(spec, env)
            have = ", ".join(env.cameras) or "no camera: a state task; use its ...Pixels-v1 variant"
            if cam is None or cam not in env.cameras:
                raise _bad(key, f"the env has no such camera (it renders {have})")
            h, w, _ = spec.shape
            if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE):
                raise _bad(key, f"image size {h} x {w} cannot be given (1 to {MAX_IMAGE_SIDE} pixels a side)")
        elif spec.type == STATE:
            if env.state_dim is not None and spec.shape[0] != env.state_dim:
                what = "proprioception" if env.layout is not None else "state"
                raise _bad(key, f"asks for {spec.shape[0]} state entries; the env's {what} has {env.state_dim}")
        elif not env.instruction:
            raise _bad(key, "the task has no language instruction to send as the prompt")


def resize_with_pad(images: np.ndarray, height: int, width: int) -> np.ndarray:
    """(..., h, w, 3) uint8 -> (..., height, width, 3): aspect kept, bilinear, zero padding.

    The same pixels as openpi's ``openpi_client.image_tools.resize_with_pad`` (PIL, as TF's
    ``resize_with_pad``); images already of that size are returned as they are.
    """
    from PIL import Image  # noqa: PLC0415  keeps PIL off eve-eval --help (+2)

    if images.shape[-3:-1] == (height, width):
        return images
    flat = images.reshape(-1, *images.shape[-3:])
    out = np.zeros((flat.shape[0], height, width, images.shape[-1]), np.uint8)
    cur_h, cur_w = images.shape[-3:-1]
    ratio = max(cur_w / width, cur_h / height)
    rh, rw = int(cur_h / ratio), int(cur_w / ratio)
    top, left = max(0, int((height - rh) / 2)), max(0, int((width - rw) / 2))
    for i, im in enumerate(flat):
        small = np.asarray(Image.fromarray(im).resize((rw, rh), resample=Image.BILINEAR))
        out[i, top : top + rh, left : left + rw] = small
    return out.reshape(*images.shape[:-3], height, width, images.shape[-1])


def _frames(x: np.ndarray, frames: int | None) -> np.ndarray:
    """(B, O, ...) -> the last ``frames`` frames (B, n, ...), or the latest frame without the axis."""
    return x[:, -1] if frames is None else x[:, x.shape[1] - frames :]


def build_fields(inputs: dict[str, InputSpec], hist: np.ndarray, env: EnvFields, *, batched: bool = True) -> dict:
    """The named fields of one request from the flat history ``hist`` (B, O, D) of ``env``.

    ``batched``: arrays keep the leading B axis (EVE's ``sample`` / ``guided_sample``); otherwise B must
    be 1 and it is dropped (openpi's plain ``infer``).
    """
    b = hist.shape[0]
    if not batched and b != 1:
        raise ValueError(f"an unbatched request holds one env, got B = {b}")
    p = env.state_dim if env.layout is not None else hist.shape[-1]
    out: dict = {}
    for key, spec in inputs.items():
        if spec.type == IMAGE:
            h, w, c = env.layout.image_shape
            img = hist[..., env.layout.proprio_dim :].reshape(*hist.shape[:2], h, w, c)
            img = np.clip(np.rint(_frames(img, spec.frames)), 0, 255).astype(np.uint8)
            val = resize_with_pad(img, spec.shape[0], spec.shape[1])
        elif spec.type == STATE:
            val = np.ascontiguousarray(_frames(hist[..., :p], spec.frames), dtype=np.float32)
        else:
            out[key] = str(env.instruction or "")
            continue
        out[key] = val if batched else val[0]
    return out


def validate_fields(req: dict, inputs: dict[str, InputSpec], *, batched: bool | None = None) -> int | None:
    """Checks a request's declared fields (server side); returns B, or None for an unbatched request.

    ``batched``: True when an EVE method asks (a leading B axis is required), None to decide by the
    first array field (openpi's plain ``infer`` may send one env or a batch). ValueError names the key.
    """
    arrays = [s for s in inputs.values() if s.type != PROMPT]
    batch = None
    first = req.get(arrays[0].key) if arrays else None
    if isinstance(first, np.ndarray) and first.ndim == len(arrays[0].value_shape(None)) + 1:
        batch = int(first.shape[0])
    for key, spec in inputs.items():
        if key not in req:
            raise ValueError(f"request has no {key!r} (the server declares it in 'eve/inputs')")
        x = req[key]
        if spec.type == PROMPT:
            if not isinstance(x, str):
                raise ValueError(f"{key!r} must be a string, got {type(x).__name__}")
            continue
        if not isinstance(x, np.ndarray):
            raise ValueError(f"{key!r} must be a numpy array, got {type(x).__name__}")
        if spec.type == IMAGE and x.dtype != np.uint8:
            raise ValueError(f"{key!r} must be uint8, got dtype {x.dtype}")
        if spec.type == STATE and x.dtype.kind not in "fiu":
            raise ValueError(f"{key!r} must be a float array, got dtype {x.dtype}")
        if batched and batch is None:
            want = "(B, " + ", ".join(map(str, spec.value_shape(None))) + ")"
            raise ValueError(f"{key!r} must have shape {want} in a batched request, got {tuple(x.shape)}")
        if tuple(x.shape) != spec.value_shape(batch):
            raise ValueError(f"{key!r} must have shape {spec.value_shape(batch)}, got {tuple(x.shape)}")
    return batch


def flat_from_fields(req: dict, inputs: dict[str, InputSpec], layout) -> np.ndarray:
    """A pixel policy's flat history (B, O, P + H * W * 3) float32 from validated batched fields.

    The inverse of :func:`build_fields` for :func:`pixel_inputs` (same size, every frame): the image's
    uint8 values as floats after the proprioception, exactly the flat observation of the env.
    """
    image = next(s for s in inputs.values() if s.type == IMAGE)
    state = next(s for s in inputs.values() if s.type == STATE)
    h, w, _ = layout.image_shape
    img = resize_with_pad(req[image.key], h, w)  # served at another size: back to the policy's own
    prop = np.asarray(req[state.key], np.float32)
    b, o = img.shape[:2]
    return np.concatenate([prop, img.reshape(b, o, -1).astype(np.float32)], axis=-1)


def pixel_inputs(
    layout, n_obs_steps: int, *, image_size: int | None = None, prompt: bool = True
) -> dict[str, InputSpec]:
    """What a shipped pixel policy declares: its camera image and proprioception, every frame, and the prompt.

    ``image_size``: ask for square images of this side instead of the policy's own (the server resizes
    them back, so the records are no longer bitwise those of the in-process policy).
    """
    shape = tuple(layout.image_shape) if image_size is None else (int(image_size), int(image_size), 3)
    out = {
        "observation/image": InputSpec("observation/image", IMAGE, shape, n_obs_steps, layout.camera),
        "observation/state": InputSpec("observation/state", STATE, (layout.proprio_dim,), n_obs_steps),
    }
    if prompt:
        out["prompt"] = InputSpec("prompt", PROMPT)
    return out


def state_inputs(obs_dim: int, n_obs_steps: int) -> dict[str, InputSpec]:
    """What a state policy declares: the flat state vector, every frame (the flattened-state protocol)."""
    return {"observation/state": InputSpec("observation/state", STATE, (int(obs_dim),), n_obs_steps)}


def env_fields(env, instruction: str | None = None) -> EnvFields:
    """The :class:`EnvFields` of a built env (any wrapper of it)."""
    base = env.unwrapped
    layout = getattr(base, "pixel_layout", None)
    space = getattr(base, "single_observation_space", None) or env.observation_space
    dim = int(space.shape[-1]) if getattr(space, "shape", None) else None
    if instruction is None and callable(getattr(base, "get_language_instruction", None)):
        instruction = base.get_language_instruction()[0]
    return EnvFields(dim if layout is None else layout.dim, layout, instruction)


def task_fields(task_name: str) -> EnvFields:
    """The :class:`EnvFields` of a task (``--tasks`` name), read from its registration: no env is built."""
    task, _ = get_task(task_name)
    if task.env_id in PIXEL_IDS:  # observed as flat pixels (eve_gym.tasks.simpler_scene, registered at 64 px)
        layout = PixelLayout(25, (POLICY_IMAGE_SIZE, POLICY_IMAGE_SIZE, 3), POLICY_CAMERA)
        return EnvFields(layout.dim, layout, task.instruction)
    ref = CHECKPOINT_DIR / DEFAULTS.get(task.env_id, "") / "config.json"
    dim = load_config(ref).obs_dim_raw if task.env_id in DEFAULTS and ref.is_file() else None
    return EnvFields(dim, None, task.instruction)
