"""eve_gym tasks: adapters (instructions, goals, cameras, horizons) and shift variants."""
