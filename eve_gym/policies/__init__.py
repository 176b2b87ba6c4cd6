"""Frozen generative chunk policies: the protocol (``base``), checkpoints (``factory``), training.

Nothing heavy is imported here: ``eve_gym.policies.factory.load_policy`` imports the modeling
modules lazily (the layout of huggingface/lerobot's policies package).
"""
