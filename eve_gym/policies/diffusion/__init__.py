"""Diffusion Policy (Chi et al.) with EVE guidance."""
