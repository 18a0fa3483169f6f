"""Rollouts with any TorchRL env and policy, success tables, T-CV / S-CV, figures, checkpoint selection."""
__all__ = []
# --- rollouts and paper A metrics ---
# --- paper B selection ---
