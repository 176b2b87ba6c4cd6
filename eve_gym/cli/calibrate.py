"""``eve-calibrate``: the STAC threshold of a policy and every trigger's TPR/TNR/AUROC on held-out rollouts.

The options are those of :class:`eve_gym.eval.config.CalibrateConfig`; the procedure is
:func:`eve_gym.eval.calibrate.calibrate`.
"""

from __future__ import annotations

import logging

import tyro

from eve_gym.eval.config import CalibrateConfig

__all__ = ["main"]


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.WARNING)
    cfg = tyro.cli(CalibrateConfig, args=argv)
    from eve_gym.eval.calibrate import calibrate  # noqa: PLC0415  cli defers the implementation (the simulator, httpx, cv2) until after parsing
    from eve_gym.reporting.calibration import format_report  # noqa: PLC0415  cli defers the implementation until after parsing

    print(format_report(calibrate(cfg)))


if __name__ == "__main__":
    main()
