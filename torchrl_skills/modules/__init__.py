"""Networks (plain nn.Modules) and their TensorDictModule wrappers."""
__all__ = []
# --- paper A: skills, encoders, heads ---
# --- paper B: visual encoders, decoders, policies ---
