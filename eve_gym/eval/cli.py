"""Old home of ``eve-eval``; kept so that console scripts installed before the move still start.

The command line is :mod:`eve_gym.cli.eval`; the run is :func:`eve_gym.eval.evaluate.run_eval`.
"""
from __future__ import annotations

from eve_gym.cli.eval import EvalArgs, main, resolve
from eve_gym.eval.evaluate import RunAborted, run_eval

__all__ = ["EvalArgs", "RunAborted", "main", "resolve", "run_eval"]
