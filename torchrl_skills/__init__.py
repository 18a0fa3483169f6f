"""torchrl_skills: parameterized skills from demonstrations and visual representations
under distribution shift, as TorchRL / TensorDict components.

Subpackages:
    keys        default TensorDict keys (documented constants)
    data        demo datasets on TorchRL replay buffers, HDF5 import/export, samplers
    modules     encoders, skill networks, policy heads
    objectives  LossModules (parameterized-skill ELBO, BC, beta-VAE, forward prediction, TCN)
    adaptation  freezing, LP-FT schedules
    evaluation  rollouts, success tables, T-CV / S-CV, figures
    envs        simulator wrappers (robosuite, MetaWorld); needs the simulators installed
"""
from torchrl_skills import keys

__version__ = "0.1.0"
__all__ = ["keys", "__version__"]
