"""Deprecated: moved to :mod:`torchrl_skills.modules.skills.networks`; every name stays importable from here for one release."""
from torchrl_skills.utils.deprecation import moved_module

__deprecated_shim__ = True
moved_module(globals(), "torchrl_skills.modules.skills.networks")
