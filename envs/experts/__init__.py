"""Scripted closed-loop experts (need the simulators)."""
__all__ = []
