"""eve_gym.eval."""
