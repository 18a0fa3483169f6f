"""Networks (plain nn.Modules) and their TensorDictModule wrappers."""
__all__ = []
# --- paper A: skills, encoders, heads ---
from torchrl_skills.modules.bc import BC_DIST, BC_HIDDEN, bc_primers, make_bc_actor  # noqa: E402

__all__ += ["make_bc_actor", "bc_primers", "BC_HIDDEN", "BC_DIST"]
# --- paper B: visual encoders, decoders, policies ---
