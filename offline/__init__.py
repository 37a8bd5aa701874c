"""Offline tools (not installed with the runtime): rendering, learning, evaluation, bags."""
