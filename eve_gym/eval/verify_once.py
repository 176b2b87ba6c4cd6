"""``eve-verify``'s work: ask the verifiers once on a real scene, to check a prompt, a server or a decoder.

Builds the task through the builder (:func:`eve_gym.eval.build.build`), runs the policy unsteered for ``step``
replans, samples K candidates, asks each named verifier (from :mod:`eve_gym.verifiers.factory`) once,
concurrently, and writes ``camera.png``, ``pivot_overlay.png``, ``<verifier>_sent.png`` and ``messages.json``
to ``out`` (the files are described in :mod:`eve_gym.cli.verify`). The command line (:mod:`eve_gym.cli.verify`)
imports this module once its arguments are parsed, so ``eve-verify --help`` loads no simulator or VLM client.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import cv2
import numpy as np

from eve_gym.eval.build import build
from eve_gym.eval.config import ArmConfig
from eve_gym.ops.selection import select_diverse
from eve_gym.verifiers.base import aclose_clients
from eve_gym.verifiers.factory import make_verifier, parse_verifier_name
from eve_gym.verifiers.inputs import make_context_fn
from eve_gym.verifiers.pivot import render_pivot_image
from eve_gym.wrappers import nominal_chunk

__all__ = ["ask_once", "verifier_names"]


def verifier_names(names: tuple[str, ...] | list[str]) -> list[tuple[str, str]]:
    """``[(backend, kind)]`` of the verifier names; an unknown name or the rollout verifier is a ``ValueError``.

    Example:
        >>> verifier_names(["oracle", "pivot"])
        [('oracle', 'pivot'), ('oracle', 'primitive'), ('vlm', 'pivot')]
    """
    out = []
    for v in names:
        out += parse_verifier_name(v)
    if ("rollout", "rollout") in out:
        raise ValueError("the rollout verifier executes candidates on the env: use eve-eval")
    return out


def _save(path: Path, img) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(np.asarray(img, np.uint8), cv2.COLOR_RGB2BGR))


def ask_once(*, task: str, verifiers, vlm_base_url, vlm_model: str, vlm_timeout_s: float, policy: str | None,
             step: int, seed: int, num_candidates: int, num_paths: int, sensor_size: int, out: str) -> list[dict]:
    """Each verifier's message (a dict per verifier, as written to ``messages.json``); the files go to ``out``.

    Raises ``ValueError`` for an unknown verifier name before any env is built, and the builder's
    ``ConfigError`` for a task or policy it refuses.
    """
    names = verifier_names(verifiers)  # NOTE: before the env: an unknown verifier name is one line, nothing built
    # unsteered: the policy runs as sampled for ``step`` replans (the base arm)
    built = build(task, ArmConfig("verify", triggers=("never",)), policy, num_candidates=num_candidates,
                  sensor_size=sensor_size, seed=seed)
    env, pol, adapter = built.env, built.policy, built.task
    _, info = env.reset(seed=seed)
    for _ in range(step):
        _, _, term, trunc, info = env.step(nominal_chunk(info))
        if bool(term.any() or trunc.any()):
            break
    inp = make_context_fn(pol, adapter)(env.unwrapped, 0, info, step=step)
    built_verifiers = [make_verifier(backend, kind, task=adapter, num_paths=num_paths, seed=seed,
                                     base_urls=vlm_base_url, model=vlm_model, timeout_s=vlm_timeout_s)
                       for backend, kind in names]

    async def ask():
        try:
            return await asyncio.gather(*[v.averify(inp) for v in built_verifiers])
        finally:
            await aclose_clients(built_verifiers)

    outputs = asyncio.run(ask())
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    _save(folder / "camera.png", inp.images[adapter.camera])
    _save(folder / "pivot_overlay.png", render_pivot_image(inp, select_diverse(inp.candidates, num_paths),
                                                           camera=adapter.camera))
    messages = []
    for o in outputs:
        if o.image_sent is not None:
            _save(folder / f"{o.verifier}_sent.png", o.image_sent)
        messages.append({"verifier": o.verifier, "choice": o.choice, "choice_label": o.choice_label,
                         "abstained": o.abstained, "parse_status": o.parse_status, "reasoning": o.reasoning,
                         "latency_s": o.latency_s, "endpoint": o.endpoint, "error": o.error, "prompt": o.prompt,
                         "raw_reply": o.raw_reply, "legibility": getattr(o, "legibility", None),
                         "trajectory": None if o.trajectory is None else np.asarray(o.trajectory).round(4).tolist()})
    state = {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v) for k, v in inp.state.items()}
    (folder / "messages.json").write_text(json.dumps({"task": task, "step": step, "seed": seed, "state": state,
                                                      "messages": messages}, indent=2, default=str))
    env.close()
    return messages
