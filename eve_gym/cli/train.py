"""``eve-train``: train a diffusion or flow-matching chunk policy on ManiSkill3 demos (resumable).

The options are those of :class:`eve_gym.training.train.TrainConfig`; the training loop is
:func:`eve_gym.training.train.train`.
"""

from __future__ import annotations

import logging

from eve_gym.training.train import TrainConfig, check_config, train

__all__ = ["main"]


def main(argv: list[str] | None = None) -> None:
    import tyro

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = tyro.cli(TrainConfig, args=argv)
    try:
        check_config(cfg)  # settings that cannot train: one line, before any demo is read or file written
    except ValueError as e:
        raise SystemExit(f"eve-train: error: {e}") from None
    print(train(cfg))


if __name__ == "__main__":
    main()
