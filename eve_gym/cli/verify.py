"""``eve-verify``: ask the verifiers once on a real scene, to check a prompt, a server or a decoder.

Builds the task, runs the shipped policy unsteered for ``--step`` replans, samples K candidates,
asks each chosen verifier once (concurrently) and writes to ``--out``:

* ``camera.png``: the verifier camera as rendered;
* ``pivot_overlay.png``: the ``--num-paths`` most diverse candidates drawn as coloured paths;
* ``<verifier>_sent.png``: the image each VLM verifier was sent (with its overlays);
* ``messages.json``: each verifier's message (choice, label, reasoning, parse status, latency,
  endpoint, error, prompt, raw reply, the image's legibility; the trajectory as a list).

Examples::

    eve-verify --task PickCube-v1@qpos0.2 --verifiers oracle --out outputs/verify
    eve-verify --task PickCube-v1 --verifiers pivot primitive --vlm-base-url http://127.0.0.1:8000/v1 \
        --vlm-model Qwen/Qwen2.5-VL-72B-Instruct --out outputs/verify
"""
from __future__ import annotations

import asyncio
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from eve_gym.eval.config import ArmConfig
from eve_gym.eval.preflight import ConfigError
from eve_gym.ops.selection import select_diverse

__all__ = ["VerifyArgs", "main", "verify_once"]

logger = logging.getLogger(__name__)


@dataclass
class VerifyArgs:
    task: str = "PickCube-v1@qpos0.2"
    verifiers: tuple[str, ...] = ("oracle",)
    """Any of: pivot, primitive (VLM), oracle-pivot, oracle-primitive, oracle (= both oracle ones), pixel-pivot,
    pixel-primitive, pixel (= both, the image-only backend on loopback); built by eve_gym.verifiers.factory."""
    vlm_base_url: tuple[str, ...] = ("http://127.0.0.1:8000/v1",)
    vlm_model: str = "Qwen/Qwen2.5-VL-72B-Instruct"
    vlm_timeout_s: float = 60.0
    policy: str | None = None
    step: int = 3
    """Replans of unsteered execution before the verifiers are asked."""
    seed: int = 0
    num_candidates: int = 40
    num_paths: int = 5
    sensor_size: int = 512
    out: str = "outputs/verify"


def _build_verifiers(args: VerifyArgs, task):
    """The verifiers ``args.verifiers`` names, from the factory (eve_gym.verifiers.factory)."""
    from eve_gym.verifiers.factory import make_verifier  # noqa: PLC0415  keeps httpx, cv2 off eve-verify --help

    return [make_verifier(backend, kind, task=task, num_paths=args.num_paths, seed=args.seed,
                          base_urls=args.vlm_base_url, model=args.vlm_model, timeout_s=args.vlm_timeout_s)
            for backend, kind in _verifier_names(args)]


def _verifier_names(args: VerifyArgs) -> list[tuple[str, str]]:
    """``[(backend, kind)]`` of ``args.verifiers``; an unknown name ends the command in one line."""
    from eve_gym.verifiers.factory import parse_verifier_name  # noqa: PLC0415  keeps httpx, cv2 off eve-verify --help

    out = []
    for v in args.verifiers:
        try:
            out += parse_verifier_name(v)
        except ValueError as e:
            raise SystemExit(f"eve-verify: {e}") from None
    if ("rollout", "rollout") in out:
        raise SystemExit("eve-verify: the rollout verifier executes candidates on the env: use eve-eval")
    return out


def verify_once(args: VerifyArgs) -> list[dict]:
    import cv2  # noqa: PLC0415  keeps cv2 off eve-verify --help

    from eve_gym.eval.build import build  # noqa: PLC0415  keeps httpx, cv2 off eve-verify --help
    from eve_gym.verifiers.base import aclose_clients  # noqa: PLC0415  keeps httpx, cv2 off eve-verify --help
    from eve_gym.verifiers.inputs import make_context_fn  # noqa: PLC0415  keeps httpx, cv2 off eve-verify --help
    from eve_gym.verifiers.pivot import render_pivot_image  # noqa: PLC0415  keeps httpx, cv2 off eve-verify --help
    from eve_gym.wrappers import nominal_chunk  # noqa: PLC0415  keeps httpx, cv2 off eve-verify --help

    _verifier_names(args)  # NOTE: before the env: an unknown verifier name is one line, nothing built
    # unsteered: the shipped policy runs as sampled for ``args.step`` replans (the base arm)
    built = build(args.task, ArmConfig("verify", triggers=("never",)), args.policy, num_candidates=args.num_candidates,
                  sensor_size=args.sensor_size, seed=args.seed)
    env, policy, task = built.env, built.policy, built.task
    _, info = env.reset(seed=args.seed)
    for _ in range(args.step):
        _, _, term, trunc, info = env.step(nominal_chunk(info))
        if bool(term.any() or trunc.any()):
            break
    inp = make_context_fn(policy, task)(env.unwrapped, 0, info, step=args.step)
    verifiers = _build_verifiers(args, task)

    async def ask():
        try:
            return await asyncio.gather(*[v.averify(inp) for v in verifiers])
        finally:
            await aclose_clients(verifiers)

    outputs = asyncio.run(ask())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save = lambda name, img: cv2.imwrite(str(out / name), cv2.cvtColor(np.asarray(img, np.uint8), cv2.COLOR_RGB2BGR))
    save("camera.png", inp.images[task.camera])
    save("pivot_overlay.png", render_pivot_image(inp, select_diverse(inp.candidates, args.num_paths),
                                                 camera=task.camera))
    messages = []
    for o in outputs:
        if o.image_sent is not None:
            save(f"{o.verifier}_sent.png", o.image_sent)
        messages.append({"verifier": o.verifier, "choice": o.choice, "choice_label": o.choice_label,
                         "abstained": o.abstained, "parse_status": o.parse_status, "reasoning": o.reasoning,
                         "latency_s": o.latency_s, "endpoint": o.endpoint, "error": o.error, "prompt": o.prompt,
                         "raw_reply": o.raw_reply, "legibility": getattr(o, "legibility", None),
                         "trajectory": None if o.trajectory is None else np.asarray(o.trajectory).round(4).tolist()})
    state = {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v) for k, v in inp.state.items()}
    (out / "messages.json").write_text(json.dumps({"task": args.task, "step": args.step, "seed": args.seed,
                                                   "state": state, "messages": messages}, indent=2, default=str))
    env.close()
    return messages


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(1)

    args = tyro.cli(VerifyArgs, args=argv, description=__doc__)
    try:
        messages = verify_once(args)
    except ConfigError as e:  # the builder's one line: an unknown task, a policy that cannot run it, ...
        raise SystemExit(f"eve-verify: error: {e}") from None
    for m in messages:
        print(f"{m['verifier']:18} -> {m['choice_label']:14} ({m['parse_status']}, {m['latency_s']:.2f} s)"
              f"{'  error: ' + m['error'] if m['error'] else ''}")
    print(f"wrote {Path(args.out).resolve()}")


if __name__ == "__main__":
    main()
