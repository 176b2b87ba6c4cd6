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

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

from eve_gym.eval.preflight import ConfigError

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


def verify_once(args: VerifyArgs) -> list[dict]:
    """Each verifier's message, the files written to ``args.out`` (:func:`eve_gym.eval.verify_once.ask_once`)."""
    from eve_gym.eval import verify_once as impl  # noqa: PLC0415  cli defers the implementation (the simulator, httpx, cv2) until after parsing

    try:
        impl.verifier_names(args.verifiers)  # an unknown name is one line, before any env is built
    except ValueError as e:
        raise SystemExit(f"eve-verify: {e}") from None
    return impl.ask_once(**dataclasses.asdict(args))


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
