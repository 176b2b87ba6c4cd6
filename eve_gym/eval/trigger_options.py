"""What an arm's triggers read from the policy's calibration: the STACMonitor options of an arm.

``calibration.json`` (the STAC and dispersion thresholds) and FIPER's ``fiper.json`` / ``fiper_rnd.safetensors``
beside a checkpoint are written by ``eve-calibrate`` (:mod:`eve_gym.eval.calibrate`); the builder
(:func:`eve_gym.eval.build.build_arm`) and preflight read them through here, so neither imports the calibration
run (which builds its rollouts through the builder).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from eve_gym.ops.fiper import rnd_networks

__all__ = [
    "FIPER_FILE",
    "FIPER_RND_FILE",
    "arm_trigger_options",
    "fiper_trigger_options",
    "load_calibration",
    "load_fiper",
    "observation_embedding",
]

#: FIPER's calibration beside the checkpoint (``eve-calibrate --fiper --write-checkpoint``), apart from
#: calibration.json
FIPER_FILE, FIPER_RND_FILE = "fiper.json", "fiper_rnd.safetensors"

logger = logging.getLogger(__name__)


def load_calibration(policy) -> tuple[dict | None, str]:
    """The calibration dict of ``policy`` and where it came from (``None, reason`` if there is none).

    A remote policy carries it as ``policy.calibration``; a local checkpoint has ``calibration.json``
    in its folder.
    """
    cal = getattr(policy, "calibration", None)
    if isinstance(cal, dict):
        return cal, f"{getattr(policy, 'url', 'policy')} metadata"
    folder = getattr(policy, "checkpoint_dir", None)
    path = Path(folder) / "calibration.json" if folder else None
    if path is not None and path.is_file():
        return json.loads(path.read_text()), str(path)
    return None, "no calibration.json beside the checkpoint"


def arm_trigger_options(arm, policy, num_candidates: int) -> dict:
    """STACMonitor keyword arguments for an :class:`~eve_gym.eval.config.ArmConfig`'s triggers.

    The "dispersion" trigger's threshold is the calibrated ``thresholds["dispersion"]`` of the
    policy's calibration times ``arm.dispersion_scale``.

    Raises:
        ValueError: when the arm uses "dispersion" and the calibration has no dispersion threshold
            (one line naming the file and the command that adds it).
    """
    opts = {
        "random_p": arm.random_p,
        "first_n": arm.first_n,
        "budget": arm.budget,
        "budget_quantile": arm.budget_quantile,
        "budget_score": arm.budget_score,
        "min_gap": arm.min_gap,
    }
    if "dispersion" in arm.triggers:
        cal, source = load_calibration(policy)
        thr = (cal or {}).get("thresholds", {}).get("dispersion")
        if thr is None:
            raise ValueError(
                f"arm {arm.name!r}: the 'dispersion' trigger needs thresholds['dispersion'] in the "
                f"calibration ({source}); run `eve-calibrate --task <task> --write-checkpoint`"
            )
        if int(cal.get("num_candidates", num_candidates)) != num_candidates:
            logger.warning("dispersion calibrated at K=%s used with K=%s", cal.get("num_candidates"), num_candidates)
        opts["dispersion_threshold"] = float(thr) * arm.dispersion_scale
    if "fiper" in arm.triggers:
        try:
            opts.update(fiper_trigger_options(policy, num_candidates))
        except ValueError as e:
            raise ValueError(f"arm {arm.name!r}: {e}") from None
    return opts


def observation_embedding(policy) -> Callable[[torch.Tensor], torch.Tensor]:
    """FIPER's embedding: ``(B, O, D) obs_history -> (B, E)`` CPU float, the policy's own ``encode_obs``.

    Raises:
        ValueError: for a policy without one (a remote or SB3 policy), in one line.
    """
    encode = getattr(policy, "encode_obs", None)
    if not callable(encode):
        raise ValueError(
            f"the 'fiper' trigger needs the policy's observation embedding (`encode_obs`), which "
            f"{type(policy).__name__} has not (a remote or SB3 policy cannot use FIPER)"
        )

    def embed(obs_history: torch.Tensor) -> torch.Tensor:
        ref = getattr(policy, "obs_keep", None)  # read per call: the policy may be moved after this is built
        x = torch.as_tensor(obs_history)
        x = x.to(ref.device) if isinstance(ref, torch.Tensor) else x  # --device: the policy's device, and back
        with torch.no_grad():
            return encode(x).float().cpu()

    return embed


def load_fiper(policy) -> tuple[dict, torch.nn.Module, torch.nn.Module]:
    """FIPER's calibration beside ``policy``'s checkpoint: (fiper.json, RND target, fitted RND predictor).

    Raises:
        ValueError: one line naming the file and the command that makes it, when a file is missing or a
            threshold is not finite (too few calibration episodes for alpha).
    """
    from safetensors.torch import load_file  # noqa: PLC0415  keeps safetensors off eve-eval --help (+2)

    fix = "run `eve-calibrate --task <task> --fiper --write-checkpoint`"
    folder = getattr(policy, "checkpoint_dir", None)
    path = Path(folder) / FIPER_FILE if folder else None
    if path is None or not path.is_file():
        where = str(path) if path is not None else f"{type(policy).__name__} has no checkpoint folder"
        raise ValueError(f"the 'fiper' trigger needs {FIPER_FILE} beside the checkpoint ({where}); {fix}")
    fip = json.loads(path.read_text())
    thr = fip.get("thresholds") or {}
    bad = [k for k in ("ace", "novelty") if thr.get(k) is None or not np.isfinite(float(thr[k]))]
    if bad:
        raise ValueError(
            f"{path} has no finite threshold for {bad} (too few successful calibration episodes "
            f"for alpha = {fip.get('alpha')}); {fix} with more --calib-episodes"
        )
    weights = path.with_name(FIPER_RND_FILE)
    if not weights.is_file():
        raise ValueError(f"the 'fiper' trigger needs {FIPER_RND_FILE} beside {path}; {fix}")
    r = fip["rnd"]
    target, predictor = rnd_networks(
        int(r["in_dim"]), hidden=int(r["hidden"]), out_dim=int(r["out_dim"]), seed=int(r["seed"])
    )
    predictor.load_state_dict(load_file(str(weights)))
    predictor.requires_grad_(False)
    return fip, target, predictor


def fiper_trigger_options(policy, num_candidates: int) -> dict:
    """STACMonitor keyword arguments of the "fiper" trigger for ``policy``: its calibrated thresholds and
    window, the RND pair and the embedding (pass them as ``make_steered(..., trigger_options=...)``).

    Raises:
        ValueError: one line, for a policy without an observation embedding, a missing or incomplete
            fiper.json, or an embedding whose size is not the one the RND was fitted on.
    """
    embed = observation_embedding(policy)
    fip, target, predictor = load_fiper(policy)
    cfg = getattr(policy, "config", None)
    if cfg is not None and hasattr(cfg, "n_obs_steps") and hasattr(cfg, "obs_dim_raw"):
        dim = int(embed(torch.zeros(1, int(cfg.n_obs_steps), int(cfg.obs_dim_raw))).shape[-1])
        if dim != int(fip["rnd"]["in_dim"]):
            raise ValueError(
                f"{FIPER_FILE} was fitted on {fip['rnd']['in_dim']}-dim embeddings, this policy's are "
                f"{dim}-dim; run `eve-calibrate --task <task> --fiper --write-checkpoint` for it"
            )
    if int(fip.get("num_candidates", num_candidates)) != num_candidates:
        logger.warning("FIPER calibrated at K=%s used with K=%s", fip.get("num_candidates"), num_candidates)
    thr = fip["thresholds"]
    return {
        "fiper_thresholds": (float(thr["ace"]), float(thr["novelty"])),
        "fiper_window": int(fip["window"]),
        "rnd": (target, predictor),
        "embed_fn": embed,
    }
