"""LossModules, one method per file."""
__all__ = []
# --- paper A ---
# --- paper B ---
