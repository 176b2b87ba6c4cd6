"""The wire format of the remote-policy protocol: openpi's msgpack + numpy encoding and EVE's field names.

openpi's policy server (``packages/openpi-client``) sends msgpack maps in which a numpy array is the
map ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": shape}`` and a numpy
scalar ``{b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}``; object, void and complex
arrays are refused (no pickle; this module refuses them when decoding too, where openpi's decoder
would build an object array from raw bytes). This module implements the same encoding, so that openpi's own client
(``openpi_client.websocket_client_policy.WebsocketClientPolicy``) and eve_gym's
:class:`~eve_gym.policies.remote.RemoteChunkPolicy` can both talk to ``eve-serve-policy``, and lists
every field of EVE's extension (documented in ``docs/remote_policy.md``). Both the server and the client
import it: the protocol lives in one place.
"""
from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

__all__ = [
    "PROTOCOL_VERSION", "packb", "unpackb",
    "META_PROTOCOL", "META_SERVER_ID", "META_POLICY", "META_METADATA", "META_METHODS", "META_RNG",
    "META_CALIBRATION", "META_CARD", "META_INPUTS",
    "OBS_STATE", "OBS_IMAGE", "OBS_WRIST_IMAGE", "PROMPT",
    "METHOD", "NUM_SAMPLES", "REFERENCE", "MASK", "GUIDANCE_SCALE", "GUIDANCE_STEPS",
    "GENERATOR_STATE", "SEED", "NOISE", "ACTIONS", "MAX_ABS", "SERVER_TIMING",
    "RNG_GENERATOR_STATE", "RNG_SEED", "RNG_NOISE",
]

#: bumped on an incompatible change of the fields below.
PROTOCOL_VERSION = 1

# -- metadata map, sent by the server once on connect
META_PROTOCOL = "eve/protocol"          # int, PROTOCOL_VERSION
META_SERVER_ID = "eve/server_id"        # str, new at every server start (a changed id = the server restarted)
META_POLICY = "eve/policy"              # str, what the server serves (a name or a folder)
META_METADATA = "eve/metadata"          # map, the PolicyMetadata fields (eve_gym/policies/base.py)
META_METHODS = "eve/methods"            # list of str: "infer" always; "sample", "guided_sample" if implemented
META_RNG = "eve/rng"                    # list of str: RNG_GENERATOR_STATE, RNG_SEED that requests may carry
META_CALIBRATION = "eve/calibration"    # map or absent: the checkpoint's calibration.json (STAC thresholds)
META_CARD = "eve/card"                  # map or absent: the checkpoint's card.json
META_INPUTS = "eve/inputs"              # map or absent: the observation fields the server reads (fields.py);
#                                         absent = the flattened-state protocol (observation/state only)

# -- request map (an openpi observation: strings to arrays and scalars)
OBS_STATE = "observation/state"         # float32 (O, D) for plain infer, (B, O, D) batched / EVE methods
#                                         (named fields: the shape eve/inputs declares, e.g. (B, O, P))
OBS_IMAGE = "observation/image"         # uint8 ([B,] [O,] H, W, 3), openpi's agent-view key (named fields)
OBS_WRIST_IMAGE = "observation/wrist_image"  # uint8, openpi's wrist-camera key (named fields)
PROMPT = "prompt"                       # str, the task's language instruction (named fields)
METHOD = "eve/method"                   # absent: plain infer; "sample" or "guided_sample"
NUM_SAMPLES = "eve/num_samples"         # int K ("sample")
REFERENCE = "eve/reference"             # float32 (B, H, A) in env action units ("guided_sample")
MASK = "eve/mask"                       # bool (B, H, A), entries the reference defines; absent = all
GUIDANCE_SCALE = "eve/guidance_scale"   # float >= 0
GUIDANCE_STEPS = "eve/guidance_steps"   # int, guide only the last n denoising steps; nil/absent = all
GENERATOR_STATE = "eve/generator_state"  # uint8 (N,), torch.Generator.get_state() of the caller (CPU)
SEED = "eve/seed"                       # int, seeds a fresh generator for this request
NOISE = "eve/noise"                     # float32 initial noise: (B, K, H, A) "sample", (B, H, A) guided,
#                                         ([B,] H, A) plain infer (openpi's Policy.infer(obs, noise=...))

# -- reply map
ACTIONS = "actions"                     # float32: (H, A) plain infer, (B, K, H, A) sample, (B, H, A) guided
MAX_ABS = "eve/max_abs"                 # float32 (B,) guided sample's largest |value| in normalised units
SERVER_TIMING = "server_timing"         # map {"infer_ms": float}, as openpi's server
# GENERATOR_STATE is echoed in the reply: the generator's state after the request.

RNG_GENERATOR_STATE = "generator_state"
RNG_SEED = "seed"
RNG_NOISE = "noise"                     # plain infer takes eve/noise: K infers reproduce one batched sample


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"arrays of dtype {obj.dtype} cannot be sent (no pickle)")
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": arr.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__} (send numpy arrays, numbers, strings, lists, maps)")


def _dtype(obj: dict) -> np.dtype:
    dtype = np.dtype(obj[b"dtype"])
    if dtype.kind in ("V", "O", "c"):  # an object array read from raw bytes would be raw pointers
        raise ValueError(f"arrays of dtype {dtype} are refused (no pickle, no objects)")
    return dtype


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=_dtype(obj), shape=tuple(obj[b"shape"]))
    if b"__npgeneric__" in obj:
        return _dtype(obj).type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    """msgpack bytes of ``obj`` with numpy arrays encoded as openpi's ``msgpack_numpy`` does.

    Example:
        >>> msg = unpackb(packb({"actions": np.arange(6, dtype=np.float32).reshape(2, 3), "n": 3}))
        >>> msg["actions"].shape, msg["actions"].dtype.str, msg["n"]
        ((2, 3), '<f4', 3)
    """
    return msgpack.packb(obj, default=_encode)


def unpackb(data: bytes) -> Any:
    """Inverse of :func:`packb`; arrays come back read-only (they view the message buffer)."""
    return msgpack.unpackb(data, object_hook=_decode)
