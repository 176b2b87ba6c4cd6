"""eve_gym.ops."""
