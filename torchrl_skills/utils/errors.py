"""Errors the CLI reports in one line (what is wrong and how to fix it), not as a traceback."""
from __future__ import annotations

__all__ = ["MissingDependencyError"]


class MissingDependencyError(ImportError):
    """An optional dependency (LIBERO's profile, ray, ...) is not installed here; the message says how to install it."""
