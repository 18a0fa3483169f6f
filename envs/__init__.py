"""Simulator layer: robosuite and MetaWorld as TorchRL envs, shift knobs, transforms, task registry.

Installed as ``torchrl_skills.envs``. Importing this package does not import a simulator;
each wrapper imports its simulator when it is built.
"""
__all__ = []
