"""``eve-train``: train a diffusion or flow-matching chunk policy on ManiSkill3 demos (resumable).

The options are those of :class:`eve_gym.training.config.TrainConfig`; the training loop is
:func:`eve_gym.training.train.train`. ``eve-train recard CHECKPOINT ...`` re-evaluates a checkpoint with other
inference settings and rewrites its card (:mod:`eve_gym.training.recard`).
"""

from __future__ import annotations

import logging
import sys

import tyro

from eve_gym.training.config import TrainConfig, check_config

__all__ = ["main"]


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["recard"]:
        from eve_gym.training.recard import main as recard_main  # noqa: PLC0415  cli defers the implementation (torch, the simulator) until the subcommand is known

        recard_main(argv[1:])
        return
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = tyro.cli(TrainConfig, args=argv)
    try:
        check_config(cfg)  # settings that cannot train: one line, before any demo is read or file written
    except ValueError as e:
        raise SystemExit(f"eve-train: error: {e}") from None
    from eve_gym.training.train import train  # noqa: PLC0415  cli defers the implementation (torch, diffusers, the simulator) until the settings are checked

    print(train(cfg))


if __name__ == "__main__":
    main()
