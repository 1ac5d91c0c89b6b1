"""Launch actions, one per module; each parses its own entity and resolves itself."""
