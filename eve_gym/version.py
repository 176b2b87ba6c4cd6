"""The version of eve_gym: a base module, so the run-folder format (:mod:`eve_gym.runs`) records it without
importing the package's public names (setup.cfg reads it too)."""

__version__ = "0.1.0"
