"""``eve-calibrate``: the STAC threshold of a policy and every trigger's TPR/TNR/AUROC on held-out rollouts.

The options are those of :class:`eve_gym.eval.calibrate.CalibrateConfig`; the procedure is
:func:`eve_gym.eval.calibrate.calibrate`.
"""

from __future__ import annotations

import logging

import tyro

from eve_gym.eval.calibrate import CalibrateConfig, calibrate
from eve_gym.reporting.calibration import format_report

__all__ = ["main"]


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.WARNING)
    cfg = tyro.cli(CalibrateConfig, args=argv)
    print(format_report(calibrate(cfg)))


if __name__ == "__main__":
    main()
