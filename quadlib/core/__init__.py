"""Basement shared by every layer: validation helpers, repository paths, atomic file writing."""
