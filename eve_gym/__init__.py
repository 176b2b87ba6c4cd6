"""eve_gym: test-time steering of frozen generative robot policies by zero-shot verifiers."""
__version__ = "0.1.0"
