"""eve_gym.wrappers."""
