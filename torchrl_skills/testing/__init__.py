"""Tiny synthetic data and networks for tests (no simulator needed)."""
__all__ = []
