"""Command-line entry points, one module per console script (``setup.cfg``): the only place that parses argv.

| command | module | what it runs |
|---|---|---|
| ``eve-eval`` (``merge``, ``report``) | :mod:`eve_gym.cli.eval` | :func:`eve_gym.eval.evaluate.run_eval` |
| ``eve-calibrate`` | :mod:`eve_gym.cli.calibrate` | :func:`eve_gym.eval.calibrate.calibrate` |
| ``eve-verify`` | :mod:`eve_gym.cli.verify` | :func:`eve_gym.eval.verify_once.ask_once` |
| ``eve-train`` | :mod:`eve_gym.cli.train` | :func:`eve_gym.training.train.train` |
| ``eve-demos`` | :mod:`eve_gym.cli.demos` | :func:`eve_gym.training.demos.generate_demos` |
| ``eve-serve-policy`` | :mod:`eve_gym.cli.serve_policy` | :class:`eve_gym.policies.serve.PolicyServer` |

Each module imports what it runs lazily or at its top; nothing below ``eve_gym.cli`` imports it.
"""
